"""The layers of ``LatentODEBlock``: its vector field (``TimeDependentField``) and its encoder and decoder
(``LinearTanh``). Plain ``nn.Module``s whose forward and ``bound()`` are the functional ops of ``fast_paths``
(the same results as calling the child layers, at less Python per call).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .fast_paths import bind_field, bind_linear_tanh, field_forward, linear_tanh_forward


class TimeDependentField(nn.Module):
    """``f_theta(h, t) = W2 tanh(W1 h + t w + b1) + b2`` (the paper's eq. 10).

    Time enters the hidden layer through its own weight vector ``w``: the same as
    feeding ``t`` as an extra input column, without building ``[h, t]`` on every
    evaluation. ``t`` may be 0-d or one time per row (``(B, 1)``, per-sample methods).
    """

    def __init__(self, latent_dim: int, hidden: int):
        super().__init__()
        self.input = nn.Linear(latent_dim, hidden)
        self.time = nn.Parameter(torch.empty(hidden).uniform_(-1 / math.sqrt(latent_dim), 1 / math.sqrt(latent_dim)))
        self.output = nn.Linear(hidden, latent_dim)

    # forward(t, h): the function itself, not a method calling it, as the solver calls it once per stage.
    forward = field_forward

    def bound(self):
        """This field as a plain function of ``(t, h)`` for one solve, the weights' transposes taken once
        (``fast_paths.bind_field``): the same bits as ``forward``."""
        return bind_field(self)


class LinearTanh(nn.Sequential):
    """``tanh(W x + b)``: an ``nn.Sequential`` of ``nn.Linear`` and ``nn.Tanh`` (its parameters and checkpoint
    keys are ``0.weight``, ``0.bias``) whose forward calls the functional ops itself. Each ``nn.Module`` call
    costs about 3 us, as much as the linear layer at a rollout's batch of one; the ops, and so the results,
    are the same. Module hooks on the two children are not run."""

    def __init__(self, in_features: int, out_features: int):
        super().__init__(nn.Linear(in_features, out_features), nn.Tanh())

    forward = linear_tanh_forward  # forward(x): likewise the function itself, one Python call fewer

    def bound(self):
        """This layer as a plain function while its weights keep their values (a rollout), its transpose taken
        once (``fast_paths.bind_linear_tanh``): the same bits as ``forward``."""
        return bind_linear_tanh(self)
