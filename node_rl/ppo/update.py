"""PPO's update: epochs of shuffled minibatches over one rollout, clipped surrogate and value losses.

A minibatch of 64 rows costs more in Python and per-op dispatch than in arithmetic, so the loop
keeps to the ops the algorithm needs: the diagnostics are computed once, after the minibatches
that they describe, and the gradient bookkeeping (``zero_grad``, gradient clipping) calls the
ops that ``torch.nn.utils`` and ``torch.optim`` call, without their per-call grouping by device
and dtype (the results are the same bits).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import torch
from torch import nn

from .compiled import CompiledOrEager


class NonFiniteLoss(RuntimeError):
    """The loss or its gradient became nan or inf; the parameters were left as they were before that minibatch."""


def explained_variance(predicted: torch.Tensor, target: torch.Tensor) -> float:
    variance = target.var()
    return float("nan") if variance == 0 else float(1 - (target - predicted).var() / variance)


def clip_gradients(parameters: list[torch.Tensor], max_norm: float) -> torch.Tensor:
    """Scales the gradients to a total 2-norm of at most ``max_norm`` and returns the norm before scaling:
    ``nn.utils.clip_grad_norm_``'s ops for tensors on one device (it also groups by device and dtype, which
    costs as much as the clipping at PPO's sizes)."""
    grads = [p.grad for p in parameters if p.grad is not None]
    total_norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads, 2.0)), 2.0)
    torch._foreach_mul_(grads, torch.clamp(max_norm / (total_norm + 1e-6), max=1.0))
    return total_norm


class MinibatchLoss(NamedTuple):
    loss: torch.Tensor  # what the update differentiates: policy - ent_coef * entropy + vf_coef * value
    policy_loss: torch.Tensor
    value_loss: torch.Tensor
    entropy: torch.Tensor  # mean over the rows
    log_ratio: torch.Tensor  # per row: log(new probability / old)
    ratio: torch.Tensor  # per row


def minibatch_loss(agent: nn.Module, obs, actions, per_row, index, config) -> MinibatchLoss:
    """PPO's loss on the rows ``index`` of the batch. ``per_row`` holds the old log-probabilities, old values,
    advantages and returns as its rows."""
    old_log_probs, old_values, advantages, target = per_row[:, index].unbind()
    _, log_prob, entropy, value = agent.get_action_and_value(obs[index], actions[index])
    log_ratio = log_prob - old_log_probs
    ratio = log_ratio.exp()

    if config.norm_adv:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    clipped_ratio = ratio.clamp(1 - config.clip_coef, 1 + config.clip_coef)
    negative_advantages = -advantages
    policy_loss = torch.max(negative_advantages * ratio, negative_advantages * clipped_ratio).mean()

    if config.clip_vloss:
        clipped = old_values + (value - old_values).clamp(-config.clip_coef, config.clip_coef)
        value_loss = 0.5 * torch.max((value - target) ** 2, (clipped - target) ** 2).mean()
    else:
        value_loss = 0.5 * ((value - target) ** 2).mean()
    entropy_mean = entropy.mean()
    loss = policy_loss - config.ent_coef * entropy_mean + config.vf_coef * value_loss
    return MinibatchLoss(loss, policy_loss, value_loss, entropy_mean, log_ratio, ratio)


def loss_function(compile: bool) -> Callable:
    """``minibatch_loss``, compiled when asked: one compiled function per training session, so that what a
    run's updates run is the same in any process (see compiled.py)."""
    return CompiledOrEager(minibatch_loss, "the minibatch loss") if compile else minibatch_loss


def ppo_update(agent: nn.Module, optimizer: torch.optim.Optimizer, obs, actions, old_log_probs, old_values,
               advantages, returns, config, loss_of: Callable = minibatch_loss) -> dict[str, float]:
    """Runs ``config.update_epochs`` epochs; returns the diagnostics of the last minibatch (and the clip fraction
    over all of them), keyed by their TensorBoard tags. ``loss_of`` is ``minibatch_loss`` or its compiled
    form (``loss_function``)."""
    batch_size, minibatch_size = obs.shape[0], config.minibatch_size
    parameters = [p for p in agent.parameters() if p.requires_grad]
    # The four per-row numbers stacked: one gather per minibatch instead of four, each a contiguous row of
    # the result (reductions over strided views may sum in another order, and change the bits).
    per_row = torch.stack((old_log_probs, old_values, advantages, returns))
    ratios = []  # each minibatch's probability ratios, for the clip fraction
    for _ in range(config.update_epochs):
        order = torch.randperm(batch_size, device=obs.device)
        for start in range(0, batch_size, minibatch_size):
            index = order[start:start + minibatch_size]
            losses = loss_of(agent, obs, actions, per_row, index, config)
            loss = losses.loss
            ratios.append(losses.ratio.detach())
            if not torch.isfinite(loss):
                raise NonFiniteLoss(f"the PPO loss became {loss.item()} (policy {losses.policy_loss.item():.4g}, "
                                    f"value {losses.value_loss.item():.4g}, entropy {losses.entropy.item():.4g})")

            for parameter in parameters:  # optimizer.zero_grad(set_to_none=True), without its profiler wrapper
                parameter.grad = None
            loss.backward()
            grad_norm = clip_gradients(parameters, config.max_grad_norm)
            if not torch.isfinite(grad_norm):  # a finite loss can still overflow its gradient
                raise NonFiniteLoss(f"the gradient norm became {grad_norm.item()} (loss {loss.item():.4g})")
            optimizer.step()
        with torch.no_grad():  # of the epoch's last minibatch
            old_approx_kl = (-losses.log_ratio).mean()
            approx_kl = ((losses.ratio - 1) - losses.log_ratio).mean()  # the low-variance estimator of KL(old || new)
        if config.target_kl is not None and approx_kl > config.target_kl:
            break

    # Minibatches are equal in size (the batch divides into them), so this is the mean of their clip fractions.
    clip_fraction = ((torch.cat(ratios) - 1.0).abs() > config.clip_coef).float().mean()
    return {
        "losses/value_loss": losses.value_loss.item(),
        "losses/policy_loss": losses.policy_loss.item(),
        "losses/entropy": losses.entropy.item(),
        "losses/old_approx_kl": old_approx_kl.item(),
        "losses/approx_kl": approx_kl.item(),
        "losses/clipfrac": clip_fraction.item(),
        "losses/explained_variance": explained_variance(old_values, returns),
    }
