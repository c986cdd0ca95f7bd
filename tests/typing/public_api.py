"""node-rl's public API used as its docs show it, for ``mypy --strict``.

Never run, only checked: the wheel test (tests/test_wheel.py) checks it against the installed wheel, as a user's
type checker sees node-rl. It must find no error in this code: every public function it calls is typed (strict
mode refuses a call to an untyped one), and ``assert_type`` pins what each call gives, so that no result of
node-rl's is ``Any`` (an ``Any`` fails ``assert_type``), and a result whose shape depends on the arguments
(``solve(..., return_stats=True)``, ``odeint`` with a tuple state or an event) has the type that call gives.
What gymnasium gives (``env.reset``) is gymnasium's ``Any``, not ours.
"""

from __future__ import annotations

from typing import Union

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor
from typing_extensions import assert_type  # typing's from Python 3.11; requires-python is 3.10

import node_rl
from node_rl import LatentODEBlock, Policy, SolverError, load_policy, odeint, odeint_adjoint, odeint_event, solve
from node_rl import solvers
from node_rl.ppo import PPOConfig, TrainingSummary, resumed_config, train
from node_rl.solvers import Event, EventRecord, MethodInfo, SolveStats


def decay(t: Tensor, y: Tensor) -> Tensor:
    return -y


def hits_zero(t: Tensor, y: Tensor) -> Tensor:
    return y[..., 0] - 0.5


def solving() -> None:
    t = torch.linspace(0.0, 1.0, 11, dtype=torch.float64)
    y0 = torch.ones(4, 2, dtype=torch.float64)
    ys = solve(decay, y0, t, "rk4", step_size=0.05)
    assert_type(ys, Tensor)
    ys, stats = solve(decay, y0, t, "dopri5", rtol=1e-6, atol=1e-8, return_stats=True)
    assert_type(stats, SolveStats)
    counts: list[Union[int, Tensor, None]] = [stats.nfe, stats.steps, stats.rejected]
    stiff = solve(decay, y0, [0.0, 1.0], "radau5", options={"max_steps": 1000})
    assert_type(stiff, Tensor)
    wanted = bool(counts)
    either = solve(decay, y0, t, "tsit5", return_stats=wanted)
    assert_type(either, Union[Tensor, tuple[Tensor, SolveStats]])
    _, with_event = solve(decay, y0, t, "dopri5", event=Event(hits_zero, terminal=True), return_stats=True)
    record = with_event.event
    assert_type(record, Union[EventRecord, None])
    if record is not None:
        assert_type(record.times, Tensor)
    try:
        solve(decay, y0, t, "no-such-method")
    except (ValueError, SolverError) as error:
        message: str = str(error)
        assert message


def torchdiffeq_drop_in() -> None:
    t = torch.linspace(0.0, 1.0, 5)
    y0 = torch.ones(3)
    assert_type(odeint(decay, y0, t, method="dopri5", rtol=1e-5, atol=1e-7), Tensor)
    assert_type(odeint(decay, y0, t, method="rk4", options={"step_size": 0.1}), Tensor)

    def pair(t: Tensor, state: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        position, velocity = state
        return velocity, -position

    states = odeint(pair, (y0, torch.zeros(3)), t)
    assert_type(states, tuple[Tensor, ...])
    event_t, solution = odeint(decay, y0, t, event_fn=hits_zero)
    assert_type(event_t, Tensor)
    field = torch.nn.Linear(3, 3)
    assert_type(odeint_adjoint(lambda t, y: field(y), y0, t, adjoint_params=tuple(field.parameters())), Tensor)
    event_time, path = odeint_event(decay, y0, torch.tensor(0.0), event_fn=hits_zero)
    assert_type(event_time, Tensor)


def the_registry() -> None:
    names: list[str] = solvers.available()
    record = solvers.info(names[0])
    assert_type(record, MethodInfo)
    order: int = record.order
    adaptive: bool = record.adaptive
    options: tuple[str, ...] = record.options
    solvers.register("my-euler", tableau=solvers.tableaux.EULER, replace=True)
    assert order >= 0 and adaptive in (True, False) and isinstance(options, tuple)


def layers() -> None:
    block = LatentODEBlock(in_features=6, out_features=64, latent_dim=16, hidden=64, method="rk4", steps=4)
    y = block(torch.randn(32, 6))
    assert_type(y, Tensor)
    assert_type(block.last_stats, Union[SolveStats, None])
    nfe: float = block.nfe
    assert nfe >= 0


def training_and_acting() -> None:
    summary = train(PPOConfig(env_id="Pendulum-v1", policy="node", total_timesteps=2048, run_dir="runs/pendulum"))
    assert_type(summary, TrainingSummary)
    final: float = summary["final_return"]
    more = train(resumed_config("runs/pendulum", {"total_timesteps": 4096}))
    assert_type(more["total_timesteps"], int)
    policy = load_policy("runs/pendulum", device="cpu", seed=0)
    assert_type(policy, Policy)
    config: PPOConfig = policy.config
    env = gym.make(config.env_id)
    obs, _ = env.reset(seed=0)
    action = policy.act(obs)
    assert_type(action, Union[np.ndarray, np.generic])
    worth = policy.value(obs, units="env")
    assert_type(worth, Union[float, np.ndarray])
    env.close()
    assert final == final and node_rl.__version__
