"""``register``: how a user adds a method of their own."""

from __future__ import annotations

from typing import Callable, Optional

import torch

from . import registry
from .explicit.runge_kutta import FIXED_GRID_OPTIONS, FixedGridRK, split_fixed_grid
from .registry import ADJOINT_MODES, Method, MethodInfo
from .stats import SolveStats
from .validation import check_outputs_finite
from .explicit.tableaux import ButcherTableau


def register(
    name: str,
    integrate: Optional[Callable] = None,
    *,
    tableau: Optional[ButcherTableau] = None,
    order: Optional[int] = None,
    adaptive: bool = False,
    implicit: bool = False,
    per_sample: bool = False,
    adjoint_modes: tuple = ADJOINT_MODES,
    options: tuple = (),
    description: str = "",
    replace: bool = False,
) -> MethodInfo:
    """Adds a method to the registry and returns its :class:`MethodInfo`.

    Either give a ``tableau`` (an explicit Runge-Kutta method, run by the in-house
    fixed-grid stepper with its ``steps``/``step_size`` controls), or an
    ``integrate(func, y0, t, config)`` function (docs/solvers.md, "Your own method",
    has a complete one). ``solve`` checks the request first, then calls it with:

    - ``func(t, y)``: the field; call it with a 0-d tensor ``t`` (a per-row
      ``(B, 1, ...)`` one if ``per_sample=True``).
    - ``y0``: the initial state; ``t``: the 1-D output times, increasing or decreasing.
    - ``config``: a :class:`SolveConfig` with ``method`` (the registered name),
      ``rtol`` and ``atol`` (the caller's or ``solve``'s defaults), ``step_size``
      (the caller's, or None; never given to an ``adaptive=True`` method) and
      ``options``, a dict of only the keys the caller passed, all among ``options=``
      (so a default is the method's own; ``steps``/``max_steps`` are checked positive
      ints). A method declaring ``steps`` must mean equal steps per output interval,
      as the in-house fixed-step methods do: event location sets it.

    It returns the solution, of shape ``(len(t), *y0.shape)`` with ``ys[0]`` equal to
    ``y0``, or ``(solution, SolveStats)``; a wrong shape is a ValueError, a non-finite
    result a SolverError. The adjoints and event location call it on other spans too:
    ``"checkpoint"`` one output interval at a time, ``"backsolve"`` backwards in time on
    a flat 1-D state, events on a finer grid and over ``t = [0, 1]`` with a mapped field.
    Every adjoint mode works for a user method as long as its solve is differentiable
    by autograd (``adjoint=None``/``"checkpoint"``) and it can solve a flat 1-D state
    backwards in time (``"backsolve"``).
    """
    if (integrate is None) == (tableau is None):
        raise ValueError("register needs exactly one of integrate= (a function) or tableau= (a ButcherTableau)")
    if tableau is not None:
        if not isinstance(tableau, ButcherTableau):
            raise TypeError(f"tableau must be a ButcherTableau, got {type(tableau).__name__}")
        if order is not None and order != tableau.order:
            raise ValueError(f"order={order} disagrees with the tableau's order {tableau.order}")
        if adaptive or implicit or per_sample or tuple(adjoint_modes) != ADJOINT_MODES:
            raise ValueError("a tableau method is explicit, fixed-step and supports every adjoint mode; "
                             "adaptive=, implicit=, per_sample= and adjoint_modes= apply to integrate= methods")
        stepper = FixedGridRK(tableau)
        info = MethodInfo(name=name, backend="user", order=tableau.order, adaptive=False,
                          options=FIXED_GRID_OPTIONS + tuple(o for o in options if o not in FIXED_GRID_OPTIONS),
                          description=description or f"user explicit Runge-Kutta, {tableau.stages} stages")
        method = Method(info=info, integrate=stepper, split=split_fixed_grid,
                                       final=stepper.final)
    else:
        if not callable(integrate):
            raise TypeError("integrate must be callable as integrate(func, y0, t, config), "
                            f"got {type(integrate).__name__}")
        if not isinstance(order, int) or order < 0:
            raise ValueError(f"order must be a non-negative int (0 if it varies), got {order!r}")
        info = MethodInfo(name=name, backend="user", order=order, adaptive=adaptive, implicit=implicit,
                          per_sample=per_sample, adjoint_modes=tuple(adjoint_modes), options=tuple(options),
                          description=description)
        method = Method(info=info, integrate=_checked(integrate, name))
    registry.add(method, replace=replace)
    return info


def _checked(integrate: Callable, name: str) -> Callable:
    def run(func, y0, t, config):
        out = integrate(func, y0, t, config)
        ys, stats = out if isinstance(out, tuple) else (out, SolveStats(nfe=None, steps=None, rejected=None))
        expected = (len(t), *y0.shape)
        if not isinstance(ys, torch.Tensor) or tuple(ys.shape) != expected:
            got = tuple(ys.shape) if isinstance(ys, torch.Tensor) else type(ys).__name__
            raise ValueError(f"method {name!r} returned {got}; a solution must have shape {expected}")
        check_outputs_finite(ys, t, name)
        return ys, stats

    return run
