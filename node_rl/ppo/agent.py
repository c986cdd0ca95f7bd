"""A run's networks and their optimizer, built from its config (training and evaluation build them the same way)."""

from __future__ import annotations

import torch

from ..adapters import ActorCritic
from .config import PPOConfig


def build_agent(config: PPOConfig, observation_space, action_space) -> ActorCritic:
    return ActorCritic.from_spaces(
        observation_space, action_space, torso=config.policy, hidden=config.hidden, latent_dim=config.latent_dim,
        ode_hidden=config.ode_hidden, method=config.solver, steps=config.ode_steps, t1=config.ode_t1,
        adjoint=config.adjoint, rtol=config.rtol, atol=config.atol, shared=not config.separate_torsos)


def make_optimizer(agent: torch.nn.Module, learning_rate: float) -> torch.optim.Optimizer:
    """Adam with eps 1e-5 (as in the PPO paper's code). The fused kernel updates every parameter in one
    call: on CPU a step costs about a quarter of the per-parameter loop's, a large share of a minibatch."""
    try:
        return torch.optim.Adam(agent.parameters(), lr=learning_rate, eps=1e-5, fused=True)
    except (RuntimeError, TypeError):  # a device or dtype without the fused kernel
        return torch.optim.Adam(agent.parameters(), lr=learning_rate, eps=1e-5)
