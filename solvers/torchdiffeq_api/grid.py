"""torchdiffeq's fixed-grid solvers, run by the in-house Runge-Kutta stepper.

``node_rl.odeint(..., method="rk4")`` must give what ``torchdiffeq.odeint`` gives: the
same grid (``t`` itself, ``options["step_size"]`` or ``options["grid_constructor"]``),
the same stages (torchdiffeq's ``rk4`` is Kutta's 3/8 rule, not classical RK4), and
outputs between grid points interpolated linearly as torchdiffeq does. What differs is
the arithmetic: each stage costs one fused operation per tableau coefficient
(``FixedGridRK.step``) instead of torchdiffeq's several, and ``func`` is called without
its wrappers. That is why this is written here rather than reused.

``plan`` says whether a call can be served here. Anything it does not recognise as a
plain, well-formed request (perturbed times, cubic interpolation, callbacks, gradients
through ``t``, bad input) is left to torchdiffeq, so that its errors and warnings stay
exactly torchdiffeq's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import torch

from ..explicit.runge_kutta import FixedGridRK
from ..explicit.tableaux import EULER, HEUN2, HEUN3, MIDPOINT, RK4_THREE_EIGHTHS
from ..fields_with_autograd import first_evaluation
from .plain_request import as_odeint_returns, flattened, plain_call

# torchdiffeq's fixed-grid method names and the tableaux that step as they do.
STEPPERS = {name: FixedGridRK(tableau) for name, tableau in
            (("euler", EULER), ("midpoint", MIDPOINT), ("rk4", RK4_THREE_EIGHTHS),
             ("heun2", HEUN2), ("heun3", HEUN3))}
SERVED_OPTIONS = ("step_size", "grid_constructor", "interp", "perturb")


@dataclass
class GridRequest:
    """A fixed-grid odeint call that the in-house stepper serves, flattened as torchdiffeq does."""

    stepper: FixedGridRK
    func: Callable
    y0: torch.Tensor
    t: torch.Tensor
    shapes: Optional[list]  # the tuple state's shapes, None for a tensor state
    step_size: object
    grid_constructor: Optional[Callable]


def plan(func, y0, t, method, options, event_fn) -> Optional[GridRequest]:
    """The request if the in-house stepper can serve it exactly, else None (torchdiffeq serves it)."""
    if event_fn is not None or method not in STEPPERS or not _plain_options(options):
        return None
    if not plain_call(func, y0, t, complex_ok=True):
        return None
    options = options or {}
    func, y0, shapes = flattened(func, y0)
    return GridRequest(STEPPERS[method], func, y0, t, shapes, options.get("step_size"),
                       options.get("grid_constructor"))


def _plain_options(options) -> bool:
    if options is None:
        return True
    if not isinstance(options, dict) or any(key not in SERVED_OPTIONS for key in options):
        return False
    if options.get("interp", "linear") != "linear" or options.get("perturb", False) is not False:
        return False
    # Both at once is torchdiffeq's ValueError.
    return options.get("step_size") is None or options.get("grid_constructor") is None


def time_grid(request: GridRequest) -> Optional[torch.Tensor]:
    """The grid torchdiffeq would step on; None where torchdiffeq would refuse it."""
    t = request.t
    if request.grid_constructor is not None:
        grid = request.grid_constructor(request.func, request.y0, t)
        if not (isinstance(grid, torch.Tensor) and grid.dim() == 1 and len(grid) >= 1 and not grid.requires_grad
                and grid[0] == t[0] and grid[-1] == t[-1]):
            return None
        return grid.to(t)
    if request.step_size is None:
        return t
    return step_size_grid(t, request.step_size)


def step_size_grid(t: torch.Tensor, step_size) -> torch.Tensor:
    """The grid torchdiffeq's fixed-grid solvers step on for ``options["step_size"]``: from ``t[0]`` in
    steps of ``step_size``, the last point moved to ``t[-1]``; set by those two times alone."""
    # As torchdiffeq builds it, in its ascending time (the negated times when t decreases).
    sign = -1.0 if len(t) > 1 and t[0] > t[-1] else 1.0
    ascending = t * sign
    count = torch.ceil((ascending[-1] - ascending[0]) / step_size + 1).item()
    grid = torch.arange(0, count, dtype=t.dtype, device=t.device) * step_size + ascending[0]
    grid[-1] = ascending[-1]
    return grid * sign


@dataclass(frozen=True)
class Schedule:
    """Everything about a solve that does not depend on the state: made once per grid.

    ``stage_times``: every stage's time, as 0-d tensors for ``func``; ``plans``: each step's
    scaled tableau (``FixedGridRK.scaled_plans``); ``outputs``: per step, how each output
    time that it reaches comes from its ends (``"start"``, ``"end"`` or a linear weight).
    """

    stage_times: tuple
    plans: tuple
    outputs: tuple


_SCHEDULES: dict = {}


def schedule(request: GridRequest) -> Optional[Schedule]:
    """The request's schedule; None where torchdiffeq would refuse its grid.

    Kept for the next call on the same times (a neural ODE solves the same grid on every
    forward pass), unless a user grid_constructor makes the grid. Made outside inference
    mode, so a schedule first made under ``inference_mode`` still serves training."""
    key = None
    if request.grid_constructor is None and isinstance(request.step_size, (int, float, type(None))):
        key = (id(request.stepper), tuple(request.t.tolist()), request.step_size, request.t.dtype, request.t.device)
        cached = _SCHEDULES.get(key)
        if cached is not None:
            return cached
    if request.grid_constructor is not None:
        # The user's constructor is given func and y0, as torchdiffeq gives them, in the caller's grad mode:
        # it may evaluate a field that differentiates inside its forward. Its grid is never kept.
        grid = time_grid(request)
    with torch.inference_mode(False), torch.no_grad():
        if request.grid_constructor is None:
            grid = time_grid(request)
        if grid is None:
            return None
        made = _make_schedule(request.stepper, request.t, grid)
    if key is not None:
        if len(_SCHEDULES) >= 64:
            _SCHEDULES.clear()
        _SCHEDULES[key] = made
    return made


def _make_schedule(stepper: FixedGridRK, t: torch.Tensor, grid: torch.Tensor) -> Schedule:
    nodes = torch.tensor(stepper._nodes, dtype=t.dtype, device=t.device)
    steps = grid[1:] - grid[:-1]
    stage_times = grid[:-1, None] + steps[:, None] * nodes
    if bool((nodes == 1).any()):
        # torchdiffeq evaluates a stage at the step's end at t1 itself, not at t0 + 1 * dt.
        stage_times[:, nodes == 1] = grid[1:, None]
    # torchdiffeq compares times in its ascending time: the negated ones when t decreases.
    sign = -1.0 if len(t) > 1 and t[0] > t[1] else 1.0
    wanted = [sign * value for value in t.tolist()]
    ends = [sign * value for value in grid.tolist()]
    by_size: dict = {}
    plans, outputs, j = [], [], 1
    for i, h in enumerate(steps.tolist()):
        if h not in by_size:
            by_size[h] = stepper.scaled_plans(h)
        plans.append(by_size[h])
        s0, s1 = ends[i], ends[i + 1]
        reached = []
        while j < len(wanted) and s1 >= wanted[j]:
            s = wanted[j]
            reached.append("start" if s == s0 else "end" if s == s1 else (s - s0) / (s1 - s0))
            j += 1
        outputs.append(tuple(reached))
    return Schedule(tuple(stage_times.reshape(-1).unbind(0)), tuple(plans), tuple(outputs))


def integrate(request: GridRequest, plan_: Schedule):
    """The solution at every ``t``, torchdiffeq's layout (a tuple for a tuple state)."""
    stepper = request.stepper
    solution = [request.y0]
    y0, times, stages = request.y0, plan_.stage_times, stepper.stages
    # Under no_grad, a field that differentiates inside its forward is given gradients (fields_with_autograd).
    func, k0 = first_evaluation(request.func, times[0], y0, "odeint") if plan_.plans else (request.func, None)
    for step, (scaled, reached) in enumerate(zip(plan_.plans, plan_.outputs)):
        y1 = stepper.step(func, y0, times[step * stages:(step + 1) * stages], *scaled, k0)
        k0 = None
        for where in reached:
            solution.append(y0 if where == "start" else y1 if where == "end" else y0 + where * (y1 - y0))
        y0 = y1
    return as_odeint_returns(torch.stack(solution), request.t, request.shapes)
