"""Action distributions, chosen from the action space in one place (``action_head``).

Each head turns the actor's output row into a distribution over actions and
converts sampled actions to what the environment takes:

- Discrete -> categorical over ``n`` choices (sent to the env plus ``start``);
- Box -> diagonal Gaussian with a learned, state-independent log-std; the sample
  is stored and scored as drawn, and only clipped to the bounds when sent to the env;
- MultiDiscrete -> independent categoricals, one per entry;
- MultiBinary -> independent Bernoullis.

The log-probabilities and entropies are written out (not taken from
``torch.distributions``, whose argument validation costs more than the maths at
these sizes); the tests compare them with ``torch.distributions``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from gymnasium import spaces
from torch import nn
from torch.nn import functional as F

from .spaces import SUPPORTED_ACTIONS

_HALF_LOG_TWO_PI = 0.5 * math.log(2 * math.pi)


class ActionHead(nn.Module):
    """The distribution family of one action space.

    Attributes:
        param_size: how many numbers per row the actor must output.
        action_shape: the shape of one action as stored in a rollout buffer.
    """

    param_size: int
    action_shape: tuple

    def sample(self, params: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def log_prob(self, params: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def sample_with_log_prob(self, params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A sample and its log-probability (a head may get the second cheaper than ``log_prob`` would)."""
        action = self.sample(params)
        return action, self.log_prob(params, action)

    def rollout_sampler(self):
        """``sample_with_log_prob`` for a stretch in which the head's own parameters keep their values (a
        rollout); a head with parameters may precompute what depends on them alone."""
        return self.sample_with_log_prob

    def entropy(self, params: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def mode(self, params: torch.Tensor) -> torch.Tensor:
        """The most likely action (deterministic evaluation)."""
        raise NotImplementedError

    def to_env(self, action: torch.Tensor) -> np.ndarray:
        """A batch of actions as the (vectorized) environment takes them."""
        raise NotImplementedError


def _categorical_log_prob(logits, index):
    return torch.gather(F.log_softmax(logits, dim=-1), -1, index.unsqueeze(-1)).squeeze(-1)


def _categorical_entropy(logits):
    log_p = F.log_softmax(logits, dim=-1)
    return -(log_p.exp() * log_p).sum(-1)


def _categorical_sample(logits):
    probabilities = F.softmax(logits.detach(), dim=-1)
    return torch.multinomial(probabilities.reshape(-1, logits.shape[-1]), 1).reshape(logits.shape[:-1])


class CategoricalHead(ActionHead):
    def __init__(self, space: spaces.Discrete):
        super().__init__()
        self.n, self.start, self.dtype = int(space.n), int(space.start), space.dtype
        self.param_size, self.action_shape = self.n, ()

    def sample(self, params):
        return _categorical_sample(params)

    def log_prob(self, params, action):
        return _categorical_log_prob(params, action.reshape(params.shape[:-1]).long())

    def entropy(self, params):
        return _categorical_entropy(params)

    def mode(self, params):
        return params.argmax(-1)

    def to_env(self, action):
        return (action.detach().cpu().numpy().astype(np.int64) + self.start).astype(self.dtype)


class DiagGaussianHead(ActionHead):
    def __init__(self, space: spaces.Box):
        super().__init__()
        self.shape = tuple(space.shape)
        size = int(np.prod(self.shape))
        self.param_size, self.action_shape = size, (size,)
        # State-independent log-std, as in CleanRL and the PPO paper's continuous-control setup.
        self.log_std = nn.Parameter(torch.zeros(size))
        low, high = space.low.reshape(-1).astype(np.float64), space.high.reshape(-1).astype(np.float64)
        self.low, self.high, self.dtype = low, high, space.dtype
        self.integer_actions = bool(np.issubdtype(self.dtype, np.integer))

    def sample(self, params):
        params = params.detach()
        return params + torch.randn_like(params) * self.log_std.detach().exp()

    def sample_with_log_prob(self, params):
        return self._sample_with(params, *self._std_and_offset())

    def rollout_sampler(self):
        std, offset = self._std_and_offset()  # made once for the rollout
        return lambda params: self._sample_with(params, std, offset)

    def _std_and_offset(self):
        """The std and the log-probability's constant part, which depend on the log-std alone."""
        log_std = self.log_std.detach()
        return log_std.exp(), log_std.sum() + _HALF_LOG_TWO_PI * self.param_size

    @staticmethod
    def _sample_with(params, std, offset):
        # The standardized deviation of a fresh sample is the noise itself: no need to recover it from the action.
        params = params.detach()
        noise = torch.randn_like(params)
        return torch.addcmul(params, noise, std), (noise * noise).sum(-1).mul_(-0.5).sub_(offset)

    def log_prob(self, params, action):
        # Actions may come back in the space's own shape (a rollout buffer's); score them flat.
        z = (action.reshape(params.shape) - params) * torch.exp(-self.log_std)
        return (-0.5 * z * z - self.log_std - _HALF_LOG_TWO_PI).sum(-1)

    def entropy(self, params):
        per_dim = 0.5 + _HALF_LOG_TWO_PI + self.log_std
        return per_dim.sum().expand(params.shape[:-1])

    def mode(self, params):
        return params

    def to_env(self, action):
        values = action.detach().cpu().numpy().reshape(action.shape[0], -1).astype(np.float64)
        # np.clip's bits, in place, without its Python wrapper (which costs more than the clipping, every step).
        np.maximum(values, self.low, out=values)
        np.minimum(values, self.high, out=values)
        if self.integer_actions:
            values = np.rint(values)
        return values.reshape(action.shape[0], *self.shape).astype(self.dtype)


class MultiCategoricalHead(ActionHead):
    def __init__(self, space: spaces.MultiDiscrete):
        super().__init__()
        self.shape = tuple(space.nvec.shape)
        self.nvec = [int(n) for n in space.nvec.reshape(-1)]
        self.start = np.asarray(space.start).reshape(-1).astype(np.int64)
        self.dtype = space.dtype
        self.param_size, self.action_shape = sum(self.nvec), (len(self.nvec),)

    def _split(self, params):
        return torch.split(params, self.nvec, dim=-1)

    def sample(self, params):
        return torch.stack([_categorical_sample(logits) for logits in self._split(params.detach())], dim=-1)

    def log_prob(self, params, action):
        action = action.reshape(*params.shape[:-1], len(self.nvec))
        return sum(_categorical_log_prob(logits, action[..., i].long()) for i, logits in enumerate(self._split(params)))

    def entropy(self, params):
        return sum(_categorical_entropy(logits) for logits in self._split(params))

    def mode(self, params):
        return torch.stack([logits.argmax(-1) for logits in self._split(params)], dim=-1)

    def to_env(self, action):
        values = action.detach().cpu().numpy().reshape(action.shape[0], -1).astype(np.int64) + self.start
        return values.reshape(action.shape[0], *self.shape).astype(self.dtype)


class BernoulliHead(ActionHead):
    def __init__(self, space: spaces.MultiBinary):
        super().__init__()
        self.shape = tuple(np.atleast_1d(space.n)) if not isinstance(space.n, int) else (space.n,)
        self.dtype = space.dtype
        size = int(np.prod(self.shape))
        self.param_size, self.action_shape = size, (size,)

    def sample(self, params):
        return torch.bernoulli(torch.sigmoid(params.detach()))

    def log_prob(self, params, action):
        action = action.reshape(params.shape).to(params.dtype)
        return -F.binary_cross_entropy_with_logits(params, action, reduction="none").sum(-1)

    def entropy(self, params):
        p = torch.sigmoid(params)
        return F.binary_cross_entropy_with_logits(params, p, reduction="none").sum(-1)

    def mode(self, params):
        return (params > 0).to(params.dtype)

    def to_env(self, action):
        return action.detach().cpu().numpy().astype(self.dtype).reshape(action.shape[0], *self.shape)


def action_head(space: spaces.Space) -> ActionHead:
    """The head for an action space; ValueError naming the space and listing the supported ones otherwise."""
    if isinstance(space, spaces.Discrete):
        return CategoricalHead(space)
    if isinstance(space, spaces.Box):
        return DiagGaussianHead(space)
    if isinstance(space, spaces.MultiDiscrete):
        return MultiCategoricalHead(space)
    if isinstance(space, spaces.MultiBinary):
        return BernoulliHead(space)
    raise ValueError(f"unsupported action space {space!r} ({type(space).__name__}); supported: {SUPPORTED_ACTIONS}")
