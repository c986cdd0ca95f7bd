"""PPO's update: epochs of shuffled minibatches over one rollout, clipped surrogate and value losses."""

from __future__ import annotations

import torch
from torch import nn


class NonFiniteLoss(RuntimeError):
    """The loss or its gradient became nan or inf; the parameters were left as they were before that minibatch."""


def explained_variance(predicted: torch.Tensor, target: torch.Tensor) -> float:
    variance = target.var()
    return float("nan") if variance == 0 else float(1 - (target - predicted).var() / variance)


def ppo_update(agent: nn.Module, optimizer: torch.optim.Optimizer, obs, actions, old_log_probs, old_values,
               advantages, returns, config) -> dict[str, float]:
    """Runs ``config.update_epochs`` epochs; returns the diagnostics of the last minibatch (and the clip fraction
    over all of them), keyed by their TensorBoard tags."""
    batch_size, minibatch_size = obs.shape[0], config.minibatch_size
    parameters = [p for p in agent.parameters() if p.requires_grad]
    clip_fractions = []
    for _ in range(config.update_epochs):
        order = torch.randperm(batch_size, device=obs.device)
        for start in range(0, batch_size, minibatch_size):
            index = order[start:start + minibatch_size]
            _, log_prob, entropy, value = agent.get_action_and_value(obs[index], actions[index])
            log_ratio = log_prob - old_log_probs[index]
            ratio = log_ratio.exp()
            with torch.no_grad():
                old_approx_kl = (-log_ratio).mean()
                approx_kl = ((ratio - 1) - log_ratio).mean()  # the low-variance estimator of KL(old || new)
                clip_fractions.append(((ratio - 1.0).abs() > config.clip_coef).float().mean())

            minibatch_advantages = advantages[index]
            if config.norm_adv:
                minibatch_advantages = (minibatch_advantages - minibatch_advantages.mean()) / (
                    minibatch_advantages.std() + 1e-8)
            clipped_ratio = ratio.clamp(1 - config.clip_coef, 1 + config.clip_coef)
            policy_loss = torch.max(-minibatch_advantages * ratio, -minibatch_advantages * clipped_ratio).mean()

            target = returns[index]
            if config.clip_vloss:
                clipped = old_values[index] + (value - old_values[index]).clamp(-config.clip_coef, config.clip_coef)
                value_loss = 0.5 * torch.max((value - target) ** 2, (clipped - target) ** 2).mean()
            else:
                value_loss = 0.5 * ((value - target) ** 2).mean()
            entropy_mean = entropy.mean()
            loss = policy_loss - config.ent_coef * entropy_mean + config.vf_coef * value_loss
            if not torch.isfinite(loss):
                raise NonFiniteLoss(f"the PPO loss became {loss.item()} (policy {policy_loss.item():.4g}, "
                                    f"value {value_loss.item():.4g}, entropy {entropy_mean.item():.4g})")

            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = nn.utils.clip_grad_norm_(parameters, config.max_grad_norm)
            if not torch.isfinite(grad_norm):  # a finite loss can still overflow its gradient
                raise NonFiniteLoss(f"the gradient norm became {grad_norm.item()} (loss {loss.item():.4g})")
            optimizer.step()
        if config.target_kl is not None and approx_kl > config.target_kl:
            break

    return {
        "losses/value_loss": value_loss.item(),
        "losses/policy_loss": policy_loss.item(),
        "losses/entropy": entropy_mean.item(),
        "losses/old_approx_kl": old_approx_kl.item(),
        "losses/approx_kl": approx_kl.item(),
        "losses/clipfrac": torch.stack(clip_fractions).mean().item(),
        "losses/explained_variance": explained_variance(old_values, returns),
    }
