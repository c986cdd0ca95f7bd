"""One fixed-grid explicit Runge-Kutta stepper that runs any Butcher tableau.

Each output interval ``[t[i], t[i+1]]`` is cut into ``n`` equal steps, so every
requested time is hit exactly (no interpolation at outputs). ``n`` comes from
``options={"steps": n}`` (per interval) or from ``step_size=`` (the largest step
allowed); with neither, one step per interval, as torchdiffeq does.

The step arithmetic is fused: each stage input and the step's result are built
with ``y.add(k, alpha=h*a)`` followed by in-place ``add_`` for further terms, so
each non-zero tableau coefficient costs one tensor operation and nothing is
allocated besides the stages themselves (RK4: seven operations per step). The
loop runs as fast as RK4 written out by hand (``python -m node_rl.bench solvers``
prints both).
"""

from __future__ import annotations

import functools
import math
from dataclasses import replace

import torch

from ..errors import SolverError
from ..fields_with_autograd import first_evaluation
from ..registry import SolveConfig
from ..stats import SolveStats
from .tableaux import ButcherTableau
from ..validation import all_finite, check_derivative

FIXED_GRID_OPTIONS = ("steps", "max_steps")


def steps_per_interval(times: list[float], config: SolveConfig) -> list[int]:
    """How many equal steps each output interval gets."""
    steps = config.options.get("steps")
    if steps is not None:
        return [steps] * (len(times) - 1)
    if config.step_size is None:
        return [1] * (len(times) - 1)
    # The small slack keeps an interval that is an exact multiple of step_size
    # from getting one extra step through rounding.
    return [max(1, math.ceil(abs(b - a) / config.step_size - 1e-9)) for a, b in zip(times, times[1:])]


def budgeted_steps(times: list[float], config: SolveConfig) -> list[int]:
    """``steps_per_interval``, refused with SolverError when the grid exceeds ``max_steps``."""
    counts = steps_per_interval(times, config)
    max_steps = config.options.get("max_steps")
    if max_steps is not None and sum(counts) > max_steps:
        raise SolverError(
            config.method, times[0],
            f"the grid needs {sum(counts)} steps but max_steps={max_steps}; raise max_steps or the step size",
            budget=True,
        )
    return counts


def split_fixed_grid(times: list[float], config: SolveConfig) -> list[list[tuple]]:
    """Per output interval, runs of about sqrt(n) steps, so checkpointing stores O(sqrt(n)) states.

    Each run is ``(ta, tb, config)`` with ``steps`` set so that the runs chain to the
    same grid as the whole solve; the step budget applies to the whole grid.
    """
    pieces_per_interval = []
    for ta, tb, n in zip(times, times[1:], budgeted_steps(times, config)):
        run = max(1, math.isqrt(n - 1) + 1)
        h = (tb - ta) / n
        pieces = []
        for first in range(0, n, run):
            count = min(run, n - first)
            end = tb if first + count == n else ta + (first + count) * h
            options = {key: value for key, value in config.options.items() if key != "max_steps"}
            options["steps"] = count
            pieces.append((ta + first * h, end, replace(config, step_size=None, options=options)))
        pieces_per_interval.append(pieces)
    return pieces_per_interval


class FixedGridRK:
    """Integrates with a fixed-grid explicit Runge-Kutta method given by its tableau."""

    def __init__(self, tableau: ButcherTableau):
        self.tableau = tableau
        self.stages = tableau.stages
        # Only the non-zero coefficients cost an operation.
        self._stage_terms = [[(j, float(a)) for j, a in enumerate(row) if a != 0] for row in tableau.a]
        self._weight_terms = [(j, float(b)) for j, b in enumerate(tableau.b) if b != 0]
        self._nodes = tuple(float(c) for c in tableau.c)
        self._grids: dict = {}
        self._plans: dict = {}

    def __call__(self, func, y0: torch.Tensor, t: torch.Tensor, config: SolveConfig):
        outputs, stats = self._run(func, y0, t, config, keep_outputs=True)
        return torch.stack(outputs), stats

    def final(self, func, y0: torch.Tensor, t: torch.Tensor, config: SolveConfig):
        """The state at ``t[-1]`` only: no output stack (``Method.final``)."""
        outputs, stats = self._run(func, y0, t, config, keep_outputs=False)
        return outputs[-1], stats

    def _run(self, func, y0, t, config, keep_outputs):
        times = t.tolist()
        counts, stats = self._plan_and_stats(times, config)
        outputs = [y0]
        y = y0
        for i, n in enumerate(counts):
            y_start = y
            grid = self._grid(times[i], times[i + 1], n, t.dtype, t.device)
            k0 = None
            if i == 0:
                # The first slope is checked, and decides, for a graph-free solve, whether func differentiates
                # inside (fields_with_autograd).
                func, k0 = first_evaluation(func, grid[0][0], y, config.method)
                check_derivative(k0, y, config.method)
            y = self._steps(func, y, n, grid, k0)
            # One finiteness check per output keeps the hot loop free of syncs;
            # the failing step is located only when something went wrong.
            if not all_finite(y):
                self._raise_non_finite(func, y_start, times[i], times[i + 1], n, t, config.method)
            if keep_outputs:
                outputs.append(y)
        if not keep_outputs:
            outputs = [y]
        return outputs, stats

    def _plan_and_stats(self, times, config):
        """Steps per interval and the (known in advance) statistics, kept per request."""
        def plan():
            counts = budgeted_steps(times, config)
            return counts, SolveStats(nfe=self.stages * sum(counts), steps=sum(counts), rejected=0)
        key = (tuple(times), config.step_size, config.options.get("steps"), config.options.get("max_steps"))
        return _cached(self._plans, key, plan)

    def advance(self, func, y, ta: float, tb: float, n: int, like: torch.Tensor):
        """``n`` equal steps from ``ta`` to ``tb``; ``like`` gives dtype/device of the times passed to ``func``."""
        return self._steps(func, y, n, self._grid(ta, tb, n, like.dtype, like.device))

    def traced_advance(self, func, y: torch.Tensor, ta: float, tb: float, n: int) -> torch.Tensor:
        """``advance`` for ``torch.compile`` to trace (``LatentODEBlock`` under PPO's ``--compile``): the grid
        is made in the graph instead of read from the cache or stored in it. A cache filled by a traced call
        would hold what the graph made, such as inference tensors from a rollout's trace, which a later
        training pass cannot use."""
        grid = (_grid_times(ta, tb, n, self._nodes, y.dtype, y.device), *self.scaled_plans((tb - ta) / n))
        return self._steps(func, y, n, grid)

    def _steps(self, func, y, n, grid, k0=None):
        """``n`` steps on ``grid``; ``k0``, when given, is the first step's first slope."""
        stage_times, later_stages, weights = grid
        stages = self.stages
        for step in range(n):
            y = self.step(func, y, stage_times[step * stages:(step + 1) * stages], later_stages, weights, k0)
            k0 = None
        return y

    def step(self, func, y, times, later_stages, weights, k0=None):
        """One step of the tableau from ``y``, with ``h`` the step size and ``t`` its start::

            k_0 = f(t_0, y),   k_i = f(t_i, y + sum_j h a_ij k_j),   y_next = y + sum_j h b_j k_j

        ``times`` are the step's stage times ``t_i = t + c_i h``; ``later_stages`` (the rows of ``h a`` from
        the second) and ``weights`` (``h b``) hold only the non-zero terms, as ``scaled_plans`` gives them.
        ``k0`` is the slope at ``y`` when the caller has it already."""
        k = [func(times[0], y) if k0 is None else k0]
        for time, plan in zip(times[1:], later_stages):
            k.append(func(time, _combine(y, k, plan)))
        return _combine(y, k, weights)

    def scaled_plans(self, h: float) -> tuple:
        """``(later_stages, weights)`` for a step of size ``h``, as ``step`` takes them."""
        return [_plan(terms, h) for terms in self._stage_terms[1:]], _plan(self._weight_terms, h)

    def _grid(self, ta, tb, n, dtype, device):
        """Stage times and step-scaled coefficients of one interval, kept for the next solve
        of the same grid (a neural ODE solves the same one on every forward pass)."""
        # Row 0 of an explicit tableau is empty: the first stage is evaluated at y itself.
        return _cached(self._grids, (ta, tb, n, dtype, device),
                       lambda: (_stage_times(ta, tb, n, self._nodes, dtype, device), *self.scaled_plans((tb - ta) / n)))

    def _raise_non_finite(self, func, y, ta, tb, n, like, method):
        # Stepped again as the interval was, in the same grad mode: a field that differentiates inside its
        # forward needs the graph it had there (under no_grad it would fail with autograd's error, not this one).
        h = (tb - ta) / n
        for step in range(n):
            y = self.advance(func, y, ta + step * h, ta + (step + 1) * h, 1, like)
            if not all_finite(y):
                raise SolverError(method, ta + (step + 1) * h,
                                  "the state became non-finite (nan or inf) in the step from "
                                  f"t={ta + step * h:.10g}")
        raise SolverError(method, tb, "the state became non-finite (nan or inf)")


CACHE_SIZE = 64  # grids (and plans) kept per stepper: a neural ODE asks for the same one at every forward pass


def _cached(cache: dict, key, make):
    """``cache[key]``, made by ``make()`` on a miss. A full cache is emptied rather than evicted entry by entry:
    the few keys a program uses come back at once, and a dict lookup is all a hit costs."""
    value = cache.get(key)
    if value is None:
        if len(cache) >= CACHE_SIZE:
            cache.clear()
        value = cache[key] = make()
    return value


@functools.lru_cache(maxsize=CACHE_SIZE)
def _stage_times(ta: float, tb: float, n: int, nodes: tuple, dtype: torch.dtype, device: torch.device) -> tuple:
    """The time of every stage of every step, as 0-d tensors for ``func``.

    Made once as one tensor and split into views; cached because a neural ODE
    solves the same grid on every forward pass, and making dozens of 0-d
    tensors costs more than the step arithmetic. Always made outside inference
    mode: a cached inference tensor would break a later solve with autograd
    (rollouts under inference_mode, then training, is the usual RL pattern).
    """
    with torch.inference_mode(False), torch.no_grad():
        return _grid_times(ta, tb, n, nodes, dtype, device)


def _grid_times(ta: float, tb: float, n: int, nodes: tuple, dtype: torch.dtype, device: torch.device) -> tuple:
    starts = torch.linspace(ta, tb, n + 1, dtype=torch.float64)[:-1]
    h = (tb - ta) / n
    grid = starts[:, None] + torch.tensor(nodes, dtype=torch.float64)[None, :] * h
    return grid.to(dtype=dtype, device=device).reshape(-1).unbind(0)


def _plan(terms, h):
    """``(first index, first coefficient, [(index, coefficient), ...])`` scaled by ``h``; None if no terms."""
    if not terms:
        return None
    (j, coef), *rest = terms
    return j, coef * h, [(i, c * h) for i, c in rest]


def _combine(y, k, plan):
    """``y + sum(coef * k[j])`` with a single allocation (``y`` itself when there are no terms)."""
    if plan is None:
        return y
    j, coef, rest = plan
    out = y.add(k[j], alpha=coef)
    for j, coef in rest:
        out.add_(k[j], alpha=coef)
    return out
