"""The events row of ``python -m node_rl.bench solvers``: torchdiffeq's bouncing-ball example, through
``node_rl.odeint_event`` and through ``torchdiffeq.odeint_event``.

As in torchdiffeq's ``examples/bouncing_ball.py``: a ball falls under gravity from a height, with its position
and velocity as a tuple state in float64; ``odeint_event`` (dopri5, ``atol = rtol = 1e-8``) runs each flight
until the position reaches the ground, the velocity is reflected with a loss of speed, and the next flight
starts at the event time. The initial time, position and velocity, gravity and the absorption are
parameters, and a loss on every event time and the final state is backpropagated, so the gradients pass
through each event time into the next flight. One contender's call is all of that: the bounces, the loss and
its backward pass.
"""

from __future__ import annotations

import torch
import torchdiffeq

from ..solvers.torchdiffeq_api.odeint import odeint as node_rl_odeint
from ..solvers.torchdiffeq_api.odeint import odeint_event as node_rl_odeint_event

BOUNCES = 8
TOLERANCES = dict(atol=1e-8, rtol=1e-8)


class BouncingBall(torch.nn.Module):
    """``d(pos, vel)/dt = (vel, -gravity)``; the ground is at ``pos = 0``."""

    def __init__(self):
        super().__init__()
        float64 = dict(dtype=torch.float64)
        self.t0 = torch.nn.Parameter(torch.tensor([0.0], **float64))
        self.init_pos = torch.nn.Parameter(torch.tensor([10.0], **float64))
        self.init_vel = torch.nn.Parameter(torch.tensor([0.0], **float64))
        self.gravity = torch.nn.Parameter(torch.tensor([9.8], **float64))
        self.absorption = torch.nn.Parameter(torch.tensor([0.2], **float64))

    def forward(self, t, state):
        pos, vel = state
        return vel, -self.gravity.expand_as(vel)

    def event_fn(self, t, state):
        pos, _ = state
        return pos  # positive in the air, zero on the ground

    def bounced(self, state):
        """The state just after a bounce: lifted off the ground by 1e-7 (so that the next flight does not
        stop at once, as in torchdiffeq's example) with its velocity reversed and reduced."""
        pos, vel = state
        return pos + 1e-7, -vel * (1 - self.absorption)


def bounce(ball: BouncingBall, odeint, odeint_event, bounces: int = BOUNCES, method: str = "dopri5"):
    """``(event times, final state, gradients of the parameters)`` of one run: the bounces, then the loss's
    backward pass."""
    t0, state = ball.t0, (ball.init_pos, ball.init_vel)
    times = []
    for _ in range(bounces):
        t0, solution = odeint_event(ball, state, t0, event_fn=ball.event_fn, reverse_time=False,
                                    odeint_interface=odeint, method=method, **TOLERANCES)
        times.append(t0)
        state = ball.bounced(tuple(s[-1] for s in solution))
    event_times = torch.stack(times)
    loss = event_times.sum() + state[0].sum() + state[1].sum()
    ball.zero_grad()
    loss.backward()
    return event_times.detach(), tuple(s.detach() for s in state), [p.grad.clone() for p in ball.parameters()]


def rows(interleaved_seconds, paired_ratio, repeats: int, row) -> list:
    """The bench row: torchdiffeq's time over node_rl's, one run each per round, taking turns."""
    ball = BouncingBall()
    seconds = interleaved_seconds({
        "node_rl": lambda: bounce(ball, node_rl_odeint, node_rl_odeint_event),
        "torchdiffeq": lambda: bounce(ball, torchdiffeq.odeint, torchdiffeq.odeint_event),
    }, repeats, 1)
    return [row("events: bouncing ball (odeint_event, tuple state, grads)",
                paired_ratio(seconds, "torchdiffeq", "node_rl"), ">= 1.0")]
