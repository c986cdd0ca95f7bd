"""The adaptive pairs against torchdiffeq (issue 28): part of ``python -m node_rl.bench solvers``.

(a) The spiral neural ODE of torchdiffeq's ``ode_demo``, as DiffEqFlux's published comparison runs it:
    a 2-d state, ``f(y) = MLP(y**3)`` with 50 tanh units, the whole trajectory of 30 points on
    [0, 1.5] fitted with Adam, dopri5 at torchdiffeq's default tolerances. Each contender trains
    from the same initial weights for the same iterations: wall time, accepted steps of the last
    forward solve, final loss. torchdiffeq's two modes (backprop through ``odeint``, and
    ``odeint_adjoint``) against ours (``solve`` with ``adjoint=None``, ``"backsolve"``,
    ``"checkpoint"``, and ``node_rl.odeint_adjoint``).
(b) ``odeint`` dopri5 forward on the solver bench's MLP field.
(c) ``odeint_adjoint`` dopri5, forward and backward, on the same field.
(d) A batch of 256 rows whose stiffness differs by row (``y' = -lam (y - cos t)``, ``lam`` from 1 to
    1000), dopri5 with per-row steps (``options={"per_row": True}``) and with one step for the batch,
    against torchode's per-sample dopri5: evaluations (summed over rows) and wall time.

The floors of (b) and (c) are the same evaluations of the field (and, for the backward pass, their
vector-Jacobian products) in a bare loop, so ``ours / floor`` is what the solver adds. (a) prints
none: an Euler-chained replay of its evaluations over the training came out slower than the solve
itself, so it measured something else; docs/solvers.md gives a single-solve floor measured apart.
"""

from __future__ import annotations

import time

import torch
import torchdiffeq

from ..solvers import solve
from ..solvers.torchdiffeq_api.odeint import odeint as node_rl_odeint
from ..solvers.torchdiffeq_api.odeint import odeint_adjoint as node_rl_odeint_adjoint

SPIRAL_POINTS, SPIRAL_T1, SPIRAL_HIDDEN, SPIRAL_LR = 30, 1.5, 50, 0.01
TRUE_A = ((-0.1, 2.0), (-2.0, -0.1))  # ode_demo's true dynamics: dy/dt = (y**3) A


class SpiralField(torch.nn.Module):
    """ode_demo's model: ``f(y) = MLP(y**3)``; counts its evaluations."""

    def __init__(self):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(2, SPIRAL_HIDDEN), torch.nn.Tanh(),
                                       torch.nn.Linear(SPIRAL_HIDDEN, 2))
        self.calls = 0

    def forward(self, t, y):
        self.calls += 1
        return self.net(y ** 3)


def spiral_data():
    """``(y0, t, target)`` in float32, the target the true dynamics' trajectory. The reference is solved in float64
    and then rounded: at rtol 1e-10, below float32's 1.2e-7, a float32 solve cannot meet its tolerance and steps
    at its smallest size (147 s against 0.2 s here); the float64 solve, rounded, is as near as a float32 target
    can be."""
    t = torch.linspace(0.0, SPIRAL_T1, SPIRAL_POINTS)
    y0 = torch.tensor([[2.0, 0.0]])
    true_a = torch.tensor(TRUE_A, dtype=torch.float64)
    with torch.no_grad():
        ys = torchdiffeq.odeint(lambda t, y: (y ** 3) @ true_a, y0.double(), t.double(), rtol=1e-10, atol=1e-12,
                                method="dopri8")
    return y0, t, ys.float()


def spiral_contenders() -> dict:
    """name -> ``predict(field, y0, t)``, the solution with the gradients of that mode."""
    return {
        "torchdiffeq odeint": lambda f, y0, t: torchdiffeq.odeint(f, y0, t),
        "torchdiffeq odeint_adjoint": lambda f, y0, t: torchdiffeq.odeint_adjoint(f, y0, t),
        "ours solve, backprop": lambda f, y0, t: solve(f, y0, t, "dopri5", adjoint=None),
        "ours solve, backsolve": lambda f, y0, t: solve(f, y0, t, "dopri5", adjoint="backsolve"),
        "ours solve, checkpoint": lambda f, y0, t: solve(f, y0, t, "dopri5", adjoint="checkpoint"),
        "ours odeint_adjoint": lambda f, y0, t: node_rl_odeint_adjoint(f, y0, t),
        # The drop-in, backprop: float32 sums rounded as torchdiffeq's (explicit/stage_sums), what that costs.
        "ours odeint": lambda f, y0, t: node_rl_odeint(f, y0, t),
    }


def train_spiral(contenders: dict, iterations: int) -> dict:
    """Adam on the whole trajectory, each contender from the same seeded weights, the contenders taking
    turns at every iteration (so a noisy machine slows them alike): per contender its seconds, the
    evaluations of its last forward solve, its final loss and the accepted steps on its final weights."""
    y0, t, target = spiral_data()
    runs = {}
    for name in contenders:
        torch.manual_seed(0)
        field = SpiralField()
        runs[name] = {"field": field, "optimizer": torch.optim.Adam(field.parameters(), lr=SPIRAL_LR), "seconds": 0.0}
    for _ in range(iterations):
        for name, predict in contenders.items():
            run, field = runs[name], runs[name]["field"]
            start = time.perf_counter()
            run["optimizer"].zero_grad()
            field.calls = 0
            loss = (predict(field, y0, t) - target).square().mean()
            run["forward_nfe"] = field.calls
            loss.backward()
            run["optimizer"].step()
            run["seconds"] += time.perf_counter() - start
            run["loss"] = loss.item()
    for run in runs.values():
        with torch.no_grad():
            run["steps"] = solve(run.pop("field"), y0, t, "dopri5", return_stats=True)[1].steps
        del run["optimizer"]
    return runs


def adjoint_floor(field, y0, t, forward_nfe: int, backward_nfe: int) -> float:
    """Seconds of ``forward_nfe`` evaluations without a graph and ``backward_nfe`` evaluations each with
    its vector-Jacobian product: what an adjoint solve cannot go below."""
    params = tuple(field.parameters())
    start = time.perf_counter()
    with torch.no_grad():
        y = y0
        for _ in range(forward_nfe):
            y = field(t[0], y)
    a = torch.ones_like(y0)
    for _ in range(backward_nfe):
        with torch.enable_grad():
            y = y0.detach().requires_grad_(True)
            out = field(t[0], y)
            torch.autograd.grad(out, (y, *params), a)
    return time.perf_counter() - start


def spiral_rows(iterations: int, row) -> list:
    runs = train_spiral(spiral_contenders(), iterations)
    for name, run in runs.items():
        print(f"  (a) spiral, {iterations} iterations: {name:28s} {run['seconds']:7.2f} s, {run['steps']} accepted "
              f"steps at the end, {run['forward_nfe']} evaluations in the last forward, final loss {run['loss']:.4g}")
    theirs = min(runs["torchdiffeq odeint"]["seconds"], runs["torchdiffeq odeint_adjoint"]["seconds"])
    ours_name = min((n for n in runs if n.startswith("ours")), key=lambda n: runs[n]["seconds"])
    ours = runs[ours_name]
    their_loss = min(runs["torchdiffeq odeint"]["loss"], runs["torchdiffeq odeint_adjoint"]["loss"])
    print(f"  (a) fastest of ours: {ours_name}")
    return [
        row("(a) spiral: fastest torchdiffeq / fastest ours", theirs / ours["seconds"], ">= 2.5"),
        row("  (a) final loss, ours / torchdiffeq's", ours["loss"] / their_loss, "<= 1.5"),
        row("(a') spiral: torchdiffeq odeint_adjoint / our backsolve",
            runs["torchdiffeq odeint_adjoint"]["seconds"] / runs["ours solve, backsolve"]["seconds"], ">= 2.0"),
        row("(a') spiral: torchdiffeq odeint_adjoint / node_rl.odeint_adjoint",
            runs["torchdiffeq odeint_adjoint"]["seconds"] / runs["ours odeint_adjoint"]["seconds"], ">= 2.0"),
    ]


def mlp_rows(field, y0, t, interleaved_seconds, paired_ratio, repeats, inner, row) -> list:
    """(b) and (c) on the solver bench's MLP field, dopri5 at rtol 1e-6, atol 1e-8."""
    tolerances = dict(rtol=1e-6, atol=1e-8)
    counts = {}
    for name, method in (("ours", "dopri5"), ("torchdiffeq", "torchdiffeq:dopri5")):
        with torch.no_grad():
            counts[name] = solve(field, y0, t, method, return_stats=True, **tolerances)[1].steps
    with torch.no_grad():
        forward = interleaved_seconds({
            "ours": lambda: node_rl_odeint(field, y0, t, **tolerances),
            "torchdiffeq": lambda: torchdiffeq.odeint(field, y0, t, **tolerances),
        }, repeats, inner)
    y0_grad = y0.clone().requires_grad_(True)
    adjoint = interleaved_seconds({
        "ours": lambda: node_rl_odeint_adjoint(field, y0_grad, t, **tolerances)[-1].sum().backward(),
        "torchdiffeq": lambda: torchdiffeq.odeint_adjoint(field, y0_grad, t, **tolerances)[-1].sum().backward(),
    }, repeats, inner)
    calls = []
    counting = lambda t_, y: (calls.append(1), field(t_, y))[1]  # noqa: E731
    with torch.no_grad():
        node_rl_odeint(counting, y0, t, **tolerances)
    forward_nfe = len(calls)
    calls.clear()
    node_rl_odeint_adjoint(counting, y0_grad, t, adjoint_params=tuple(field.parameters()),
                           **tolerances)[-1].sum().backward()
    backward_nfe = len(calls) - forward_nfe
    forward_floor = min(adjoint_floor(field, y0, t, forward_nfe, 0) for _ in range(repeats))
    adjoint_floor_s = min(adjoint_floor(field, y0, t, forward_nfe, backward_nfe) for _ in range(repeats))
    print(f"  (b) odeint dopri5 forward: accepted steps ours {counts['ours']}, torchdiffeq {counts['torchdiffeq']}; "
          f"{forward_nfe} evaluations; (c) odeint_adjoint: {backward_nfe} evaluations backward")
    return [
        row("(b) odeint dopri5 forward: torchdiffeq / ours", paired_ratio(forward, "torchdiffeq", "ours"), ">= 1.5"),
        row("  (b) accepted steps, ours / torchdiffeq's", counts["ours"] / counts["torchdiffeq"], "<= 1.0"),
        row("  (b) ours / its floor (the best of each)", min(forward["ours"]) / forward_floor),
        row("(c) odeint_adjoint dopri5 fwd+bwd: torchdiffeq / ours", paired_ratio(adjoint, "torchdiffeq", "ours"),
            ">= 1.5"),
        row("  (c) ours / its floor (the best of each)", min(adjoint["ours"]) / adjoint_floor_s),
    ]


PER_ROW_BATCH, PER_ROW_DIM = 256, 4


def per_row_rows(interleaved_seconds, paired_ratio, repeats, row) -> list:
    """(d): per-row steps against one step for the batch, and against torchode's per-sample dopri5."""
    lam = torch.logspace(0, 3, PER_ROW_BATCH, dtype=torch.float64)[:, None]
    field = lambda t, y: -lam * (y - torch.cos(t))  # noqa: E731
    y0 = torch.zeros(PER_ROW_BATCH, PER_ROW_DIM, dtype=torch.float64)
    t = torch.linspace(0.0, 2.0, 3, dtype=torch.float64)
    tolerances = dict(rtol=1e-6, atol=1e-9)
    calls = {
        "per_row": lambda: solve(field, y0, t, "dopri5", options={"per_row": True}, return_stats=True, **tolerances),
        "shared": lambda: solve(field, y0, t, "dopri5", return_stats=True, **tolerances),
        "torchode": lambda: solve(field, y0, t, "torchode:dopri5", return_stats=True, **tolerances),
    }
    with torch.no_grad():
        evaluations = {name: call()[1].nfe for name, call in calls.items()}
        seconds = interleaved_seconds(calls, max(3, repeats // 8), 1)
    total = {name: int(nfe.sum()) if isinstance(nfe, torch.Tensor) else int(nfe) * PER_ROW_BATCH
             for name, nfe in evaluations.items()}
    print(f"  (d) {PER_ROW_BATCH} rows, lam 1 to 1000: evaluations summed over rows: per-row {total['per_row']:,}, "
          f"shared {total['shared']:,}, torchode {total['torchode']:,}; best seconds: "
          + ", ".join(f"{name} {min(values):.3f}" for name, values in seconds.items()))
    return [
        row("(d) per-row evaluations / shared-step evaluations", total["per_row"] / total["shared"], "<= 1.0"),
        row("(d) torchode:dopri5 wall / ours per-row", paired_ratio(seconds, "torchode", "per_row"), ">= 1.0"),
        row("  (d) shared-step wall / per-row wall", paired_ratio(seconds, "shared", "per_row")),
    ]
