"""How much memory a run's sizes imply, part by part, from its settings and its spaces alone (no network
is built): what ``size_bounds`` weighs against this machine's memory before a run starts.

Each part is a lower estimate of what PPO keeps at its peak, so that a refusal is sure: a request this
refuses cannot run here, while one it passes may still be slow. The constants were measured on CPU with
float32 networks (rk4, latent 16, ODE hidden 64: about 2.7 KB of saved activations per ODE step and row of
the minibatch, 22 KB of autograd graph per step whatever the rows, and 3.4 KB of cached time grid per step).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

FLOAT_BYTES = 4
# Each parameter's value, its gradient and Adam's two moments.
COPIES_PER_PARAMETER = 4
# The fixed-grid stepper caches one 0-d tensor per stage time of the grid (runge_kutta._stage_times): a
# tensor object, not just its 8 bytes of float64.
GRID_BYTES_PER_STAGE = 700
# The autograd graph of one field evaluation and its stage arithmetic (nodes, saved-tensor records),
# whatever the minibatch's rows: at a minibatch of 16 rk4 rows it is most of an ODE step's memory.
GRAPH_BYTES_PER_STAGE = 5_000
# Each minibatch's probability ratios are kept over an update's epochs (update.ppo_update, for the clip
# fraction), then joined and compared: three floats per row and epoch.
RATIO_FLOATS_PER_ROW = 3
# Per row of the batch: log-probability, value, reward, episode end, advantage, return, and the four
# stacked again for the minibatch gather.
ROLLOUT_FLOATS_PER_ROW = 10

NETWORKS = "the networks and their optimizer state"
ROLLOUT = "the rollout buffer"
ACTIVATIONS = "the activations that a minibatch's backward pass keeps"
GRID = "the ODE's cached time grid"
RATIOS = "the update's record of probability ratios"

# The settings that each part grows with (the ones to lower when it does not fit).
GROWS_WITH = {
    NETWORKS: ("hidden", "latent_dim", "ode_hidden"),
    ROLLOUT: ("num_envs", "num_steps"),
    ACTIVATIONS: ("hidden", "latent_dim", "ode_hidden", "ode_steps", "num_envs", "num_steps"),
    GRID: ("ode_steps",),
    RATIOS: ("update_epochs", "num_envs", "num_steps"),
}
SIZE_SETTINGS = ("hidden", "latent_dim", "ode_hidden", "ode_steps", "num_envs", "num_steps", "update_epochs")


class Shapes(NamedTuple):
    """What the environment and the solver fix: the networks' ends and the cost of one ODE step."""
    obs_size: int  # a flattened observation row
    action_params: int  # numbers per row the actor outputs
    action_dims: int  # numbers per row of a stored action
    head_parameters: int  # the action head's own (a Gaussian's log-std)
    stages: int  # field evaluations per ODE step


class Sizes(NamedTuple):
    """The settings the estimate reads (a PPOConfig's fields of those names)."""
    policy: str
    hidden: int
    latent_dim: int
    ode_hidden: int
    ode_steps: Optional[int]  # None: an adaptive solver, whose steps depend on the data
    adjoint: Optional[str]
    separate_torsos: bool
    num_envs: int
    num_steps: int
    num_minibatches: int
    update_epochs: int

    @classmethod
    def of(cls, config) -> "Sizes":
        return cls(*(getattr(config, name) for name in cls._fields))


def _parameters(sizes: Sizes, shapes: Shapes) -> int:
    """The networks' parameters, as adapters.ActorCritic.from_spaces builds them."""
    o, h, p = shapes.obs_size, sizes.hidden, shapes.action_params
    if sizes.policy == "mlp":
        actor = o * h + h + h * h + h + h * p + p
        critic = o * h + h + h * h + h + h + 1
        return actor + critic + shapes.head_parameters
    latent, field = sizes.latent_dim, sizes.ode_hidden
    block = (o * latent + latent) + (latent * field + 2 * field + field * latent + latent) + (latent * h + h)
    torsos = 1 if not sizes.separate_torsos else 2
    return torsos * block + (h * p + p) + (h + 1) + shapes.head_parameters


def _steps_kept(sizes: Sizes) -> int:
    """ODE steps whose activations the backward pass holds at once."""
    steps = sizes.ode_steps or 1
    if sizes.adjoint == "backsolve":  # one step at a time, with the adjoint's own state
        return 2
    if sizes.adjoint == "checkpoint":  # a state per run of about sqrt(n) steps, and one run's activations
        return 2 * (math.isqrt(steps) + 1)
    return steps


def _activation_floats(sizes: Sizes, shapes: Shapes) -> int:
    """Floats that one row of a minibatch keeps for the backward pass."""
    h = sizes.hidden
    if sizes.policy == "mlp":  # two nets of two tanh layers: each layer's output before and after tanh
        return shapes.obs_size + 2 * 2 * 2 * h + shapes.action_params + 1
    per_step = shapes.stages * (2 * sizes.ode_hidden + 4 * sizes.latent_dim)  # measured: 3 KB a step for rk4
    torso = 2 * sizes.latent_dim + _steps_kept(sizes) * per_step + 2 * h
    torsos = 1 if not sizes.separate_torsos else 2
    return shapes.obs_size + torsos * torso + shapes.action_params + 1


def _graph_bytes(sizes: Sizes, shapes: Shapes) -> int:
    """The autograd graph that the ODE steps of one minibatch's forward pass leave for its backward."""
    if sizes.policy == "mlp":
        return 0
    torsos = 1 if not sizes.separate_torsos else 2
    return torsos * _steps_kept(sizes) * shapes.stages * GRAPH_BYTES_PER_STAGE


def parts(sizes: Sizes, shapes: Shapes) -> dict[str, int]:
    """``{part: bytes}``: a lower estimate of the memory each part of a run takes at its peak."""
    batch = sizes.num_envs * sizes.num_steps
    minibatch = max(1, batch // sizes.num_minibatches)
    estimate = {
        NETWORKS: _parameters(sizes, shapes) * COPIES_PER_PARAMETER * FLOAT_BYTES,
        # Actions may be int64: two floats' worth each.
        ROLLOUT: batch * (shapes.obs_size + 2 * shapes.action_dims + ROLLOUT_FLOATS_PER_ROW) * FLOAT_BYTES,
        ACTIVATIONS: minibatch * _activation_floats(sizes, shapes) * FLOAT_BYTES + _graph_bytes(sizes, shapes),
        RATIOS: sizes.update_epochs * batch * RATIO_FLOATS_PER_ROW * FLOAT_BYTES,
    }
    if sizes.policy == "node" and sizes.ode_steps is not None:
        estimate[GRID] = sizes.ode_steps * shapes.stages * GRID_BYTES_PER_STAGE
    return estimate
