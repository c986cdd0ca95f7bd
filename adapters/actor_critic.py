"""``ActorCritic``: PPO's policy and value networks for any supported Gymnasium spaces.

Two torsos:

- ``"mlp"``, the PPO baseline as in CleanRL: separate actor and critic networks,
  each two tanh layers of ``hidden`` units, orthogonal initialisation (gain sqrt(2),
  0.01 for the actor's output, 1 for the critic's);
- ``"node"``, the paper's Continuum architecture (its Fig. 3): one
  ``LatentODEBlock`` (encoder -> neural ODE -> decoder to ``hidden`` features)
  shared by a linear actor head and a linear critic head; ``shared=False`` gives
  the actor and the critic a block each.

Inputs are flattened observation rows (``adapters.spaces``); the action
distribution comes from the action space (``adapters.distributions``).
"""

from __future__ import annotations

import math
from typing import Callable, Optional

import numpy as np
import torch
from gymnasium import spaces
from torch import nn
from torch.nn import functional as F

from ..latent import LatentODEBlock, has_hooks
from .distributions import ActionHead, action_head
from .spaces import observation_size

TORSOS = ("mlp", "node")


def layer_init(layer: nn.Linear, gain: float = math.sqrt(2), bias: float = 0.0) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.constant_(layer.bias, bias)
    return layer


class TanhMLP(nn.Sequential):
    """Linear, tanh, linear, tanh, linear: an ``nn.Sequential`` (so its parameters and checkpoint keys are
    the usual ``0.weight`` ... ``4.bias``) whose forward calls the functional ops directly. At PPO's sizes
    a forward costs about as much in ``nn.Module`` dispatch (five child calls) as in arithmetic; the ops
    are the same, so the results are bit-identical. Module hooks on the children are not run."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        first, _, second, _, last = self
        x = torch.tanh(F.linear(x, first.weight, first.bias))
        x = torch.tanh(F.linear(x, second.weight, second.bias))
        return F.linear(x, last.weight, last.bias)

    def bound(self) -> Callable[[torch.Tensor], torch.Tensor]:
        """This network as a plain function while its weights keep their values (a rollout): the transposes
        that ``F.linear`` takes on every call are taken once (on a 2-d input it is ``addmm(bias, x,
        weight.t())``, so the bits are the same)."""
        first, _, second, _, last = self
        w1, w2, w3 = first.weight.t(), second.weight.t(), last.weight.t()
        b1, b2, b3 = first.bias, second.bias, last.bias

        def forward(x: torch.Tensor) -> torch.Tensor:
            if x.ndim != 2:
                return self.forward(x)
            return torch.addmm(b3, torch.tanh(torch.addmm(b2, torch.tanh(torch.addmm(b1, x, w1)), w2)), w3)
        return forward


def _bound_linear(layer: nn.Linear) -> Callable[[torch.Tensor], torch.Tensor]:
    weight_t, bias = layer.weight.t(), layer.bias
    return lambda x: torch.addmm(bias, x, weight_t) if x.ndim == 2 and bias is not None else layer(x)


def bound(module: nn.Module) -> Callable[[torch.Tensor], torch.Tensor]:
    """``module`` as a function for a stretch in which its parameters keep their values (see
    ``ActorCritic.rollout_act``); the module itself when it has hooks or is not one of ours to bind."""
    if has_hooks(module):
        return module
    if isinstance(module, (TanhMLP, LatentODEBlock)):
        return module.bound()
    if type(module) is nn.Linear:
        return _bound_linear(module)
    return module


def mlp(in_features: int, hidden: int, out_features: int, out_gain: float) -> TanhMLP:
    return TanhMLP(layer_init(nn.Linear(in_features, hidden)), nn.Tanh(),
                   layer_init(nn.Linear(hidden, hidden)), nn.Tanh(),
                   layer_init(nn.Linear(hidden, out_features), gain=out_gain))


class ActorCritic(nn.Module):
    """Actor and critic over flattened observations.

    Use ``ActorCritic.from_spaces``; the constructor takes the parts.
    """

    def __init__(self, head: ActionHead, actor: nn.Module, critic: nn.Module,
                 shared_torso: Optional[nn.Module] = None):
        super().__init__()
        self.head = head
        self.actor = actor  # features (or observations) -> distribution parameters
        self.critic = critic  # features (or observations) -> value
        self.shared_torso = shared_torso  # run once for both when set

    @classmethod
    def from_spaces(cls, observation_space: spaces.Space, action_space: spaces.Space, torso: str = "mlp", *,
                    hidden: int = 64, latent_dim: int = 16, ode_hidden: int = 64, method: str = "rk4",
                    steps: Optional[int] = None, t1: float = 1.0, adjoint: Optional[str] = None, rtol: float = 1e-3,
                    atol: float = 1e-4, shared: bool = True, reconstruction: bool = False) -> "ActorCritic":
        """Builds the networks for these spaces.

        Args:
            observation_space: the environment's observation space (``SUPPORTED_OBSERVATIONS``).
            action_space: the environment's action space (``SUPPORTED_ACTIONS``).
            torso: ``"mlp"`` (PPO baseline) or ``"node"`` (LatentODEBlock torso).
            hidden: width of the MLP layers, and the number of features the ODE block decodes to.
            latent_dim: the ``LatentODEBlock``'s ``latent_dim`` (``node`` torso only, as are the seven below).
            ode_hidden: the block's ``hidden``, the width of its vector field.
            method: the block's solver.
            steps: the block's fixed-step count.
            t1: the block's integration time.
            adjoint: the block's adjoint mode.
            rtol: the block's relative tolerance (adaptive methods).
            atol: the block's absolute tolerance (adaptive methods).
            shared: one block for actor and critic (the paper's Fig. 3) or one each.
            reconstruction: give the block(s) a reconstruction head for an autoencoder loss.
        """
        if torso not in TORSOS:
            raise ValueError(f"torso must be one of {list(TORSOS)}, got {torso!r}")
        obs_size = observation_size(observation_space)  # ValueError for unsupported spaces
        head = action_head(action_space)
        if torso == "mlp":
            return cls(head, mlp(obs_size, hidden, head.param_size, 0.01), mlp(obs_size, hidden, 1, 1.0))

        def block():
            made = LatentODEBlock(obs_size, hidden, latent_dim=latent_dim, hidden=ode_hidden, method=method,
                                  steps=steps, t1=t1, adjoint=adjoint, rtol=rtol, atol=atol,
                                  reconstruction=reconstruction)
            for layer in (made.encoder[0], made.decoder[0]):
                layer_init(layer)
            return made

        actor_head = layer_init(nn.Linear(hidden, head.param_size), gain=0.01)
        critic_head = layer_init(nn.Linear(hidden, 1), gain=1.0)
        if shared:
            return cls(head, actor_head, critic_head, shared_torso=block())
        return cls(head, nn.Sequential(block(), actor_head), nn.Sequential(block(), critic_head))

    # -- the two heads ---------------------------------------------------------------------

    def _inputs(self, obs: torch.Tensor) -> torch.Tensor:
        return obs if self.shared_torso is None else self.shared_torso(obs)

    def get_value(self, obs: torch.Tensor) -> torch.Tensor:
        """State values, shape ``(B,)``."""
        return self.critic(self._inputs(obs)).squeeze(-1)

    def get_action_and_value(self, obs: torch.Tensor, action: Optional[torch.Tensor] = None):
        """``(action, log_prob, entropy, value)``; samples an action unless one is given (for the PPO loss)."""
        inputs = self._inputs(obs)
        params = self.actor(inputs)
        if action is None:
            # An action is data, not a function of the parameters (its log-probability is).
            action = self.head.sample(params.detach())
        return action, self.head.log_prob(params, action), self.head.entropy(params), self.critic(inputs).squeeze(-1)

    def act(self, obs: torch.Tensor):
        """``(action, log_prob, value)`` for collecting a rollout: a sampled action, without the entropy."""
        inputs = self._inputs(obs)
        action, log_prob = self.head.sample_with_log_prob(self.actor(inputs))
        return action, log_prob, self.critic(inputs).squeeze(-1)

    def rollout_act(self) -> Callable[[torch.Tensor], tuple]:
        """``act`` for one rollout, during which the parameters keep their values: what depends on them
        alone (the weights' transposes, the Gaussian's std and log-probability offset) is computed here once
        instead of at every step. Same ops, so the same bits as ``act``; build a new one after the
        parameters change (the collector builds one per rollout)."""
        torso = None if self.shared_torso is None else bound(self.shared_torso)
        actor, critic = bound(self.actor), bound(self.critic)
        sample = self.head.rollout_sampler()

        def act(obs: torch.Tensor):
            inputs = obs if torso is None else torso(obs)
            action, log_prob = sample(actor(inputs))
            return action, log_prob, critic(inputs).squeeze(-1)
        return act

    def act_deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """The most likely action (for evaluation)."""
        return self.head.mode(self.actor(self._inputs(obs)))

    def to_env(self, action: torch.Tensor) -> np.ndarray:
        """A batch of actions as the vectorized environment takes them (Box actions clipped to the bounds)."""
        return self.head.to_env(action)

    # -- neural-ODE bookkeeping ------------------------------------------------------------

    @property
    def ode_blocks(self) -> list[LatentODEBlock]:
        return [m for m in self.modules() if isinstance(m, LatentODEBlock)]

    @property
    def ode_nfe(self) -> float:
        """Vector-field evaluations of each block's last forward pass, summed (nan for an MLP torso).

        With separate actor and critic blocks the two counts may come from different
        calls (``get_value`` runs only the critic's); ``get_action_and_value`` runs both."""
        blocks = self.ode_blocks
        return sum(b.nfe for b in blocks) if blocks else float("nan")

    def reconstruction_loss(self, obs: torch.Tensor) -> torch.Tensor:
        """The blocks' autoencoder loss on ``obs`` (built with ``reconstruction=True``)."""
        blocks = self.ode_blocks
        if not blocks:
            raise ValueError("the MLP torso has no reconstruction loss; use torso='node' with reconstruction=True")
        return sum(b.reconstruction_loss(obs) for b in blocks) / len(blocks)
