"""``solve``: one call over every registered integrator."""

from __future__ import annotations

from typing import Callable, Iterable, Literal, Mapping, Optional, Sequence, Union, overload

import torch

from . import registry
from .events import Event, as_event, check_event_request, solve_with_event
from .registry import SolveConfig
from .run import run_checked
from .stats import SolveStats
from .validation import (as_time_tensor, check_adjoint, check_func, check_options, check_step_controls,
                         check_time_gradient, check_times, check_tolerances, check_y0)


# What a user's type checker reads of ``solve``: the result's shape depends on ``return_stats``, so each value of
# it has an overload of its own (the body is the last definition).
VectorField = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
EventFunction = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
TimeGrid = Union[torch.Tensor, Sequence[float]]


@overload
def solve(func: VectorField, y0: torch.Tensor, t: TimeGrid, method: str = ..., *, rtol: float = ..., atol: float = ...,
          step_size: Optional[float] = ..., adjoint: Optional[str] = ...,
          adjoint_params: Optional[Iterable[torch.Tensor]] = ..., options: Optional[Mapping[str, object]] = ...,
          return_stats: Literal[False] = ..., event: Union[EventFunction, Event, None] = ...) -> torch.Tensor: ...


@overload
def solve(func: VectorField, y0: torch.Tensor, t: TimeGrid, method: str = ..., *, rtol: float = ..., atol: float = ...,
          step_size: Optional[float] = ..., adjoint: Optional[str] = ...,
          adjoint_params: Optional[Iterable[torch.Tensor]] = ..., options: Optional[Mapping[str, object]] = ...,
          return_stats: Literal[True], event: Union[EventFunction, Event, None] = ...
          ) -> tuple[torch.Tensor, SolveStats]: ...


@overload
def solve(func: VectorField, y0: torch.Tensor, t: TimeGrid, method: str = ..., *, rtol: float = ..., atol: float = ...,
          step_size: Optional[float] = ..., adjoint: Optional[str] = ...,
          adjoint_params: Optional[Iterable[torch.Tensor]] = ..., options: Optional[Mapping[str, object]] = ...,
          return_stats: bool, event: Union[EventFunction, Event, None] = ...
          ) -> Union[torch.Tensor, tuple[torch.Tensor, SolveStats]]: ...


def solve(
    func: VectorField,
    y0: torch.Tensor,
    t: TimeGrid,
    method: str = "dopri5",
    *,
    rtol: float = 1e-7,
    atol: float = 1e-9,
    step_size: Optional[float] = None,
    adjoint: Optional[str] = None,
    adjoint_params: Optional[Iterable[torch.Tensor]] = None,
    options: Optional[Mapping[str, object]] = None,
    return_stats: bool = False,
    event: Union[EventFunction, Event, None] = None,
) -> Union[torch.Tensor, tuple[torch.Tensor, SolveStats]]:
    """Integrates ``dy/dt = func(t, y)`` from ``y(t[0]) = y0`` and returns ``y`` at every time in ``t``.

    Args:
        func: the vector field, ``func(t, y) -> dy/dt`` with the shape and dtype of ``y``.
            ``t`` is a 0-d tensor (for per-sample methods, a ``(B, 1, ...)`` tensor).
        y0: initial state, a floating-point tensor of any shape.
        t: 1-D tensor (or list) of strictly increasing or strictly decreasing times,
            same dtype and device as ``y0``.
        method: a name from ``node_rl.solvers.available()``.
        rtol: relative error tolerance of adaptive methods (and the Newton tolerance of
            the fixed-step implicit ones).
        atol: absolute error tolerance, as ``rtol``.
        step_size: largest step of a fixed-step method (each output interval is cut
            into equal steps no longer than this).
        adjoint: ``None`` backpropagates through the solver; ``"backsolve"`` solves the
            adjoint ODE backwards (memory independent of the step count, except for the
            implicit methods, which keep each step's state but no graph);
            ``"checkpoint"`` stores a few states and recomputes between them.
        adjoint_params: the tensors to differentiate with ``"backsolve"`` when ``func``
            is not an ``nn.Module`` (``()`` if none).
        options: method-specific settings; ``info(method).options`` lists the keys.
        return_stats: also return a :class:`SolveStats` (``nfe``, ``steps``, ``rejected``).
        event: ``g(t, y)`` (one value per batch row) or an ``events.Event`` with its direction,
            whether it is terminal, its scan and tolerance. Each row's first zero crossing of
            ``g`` is located; a terminal event holds the row at its event state for later
            outputs. ``stats.event`` holds the times (with gradients), the rows that fired and
            the states.

    Returns:
        A tensor of shape ``(len(t), *y0.shape)``, or ``(ys, stats)`` with ``return_stats``.

    Raises:
        ValueError, TypeError: bad input, before any work is done.
        SolverError: the solve could not reach the last time.
    """
    check_func(func)
    check_y0(y0)
    t = as_time_tensor(t, y0)
    check_times(t, y0)
    chosen = registry.get(method)
    info = chosen.info
    options = check_options(info, options)
    check_tolerances(info, rtol, atol)
    check_step_controls(info, step_size, options)
    params = check_adjoint(info, adjoint, func, adjoint_params)
    check_time_gradient(info, adjoint, t)
    config = SolveConfig(method=method, rtol=rtol, atol=atol, step_size=step_size, options=options)
    if event is not None:
        event = as_event(event)
        check_event_request(config, t)
        ys, stats = solve_with_event(chosen, func, y0, t, config, adjoint, params, event)
    else:
        ys, stats = run_checked(chosen, func, y0, t, config, adjoint, params)
    return (ys, stats) if return_stats else ys
