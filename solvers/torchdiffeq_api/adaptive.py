"""torchdiffeq's dopri5 and bosh3 (and tsit5, which torchdiffeq 0.2.5 lacks) run by the in-house
adaptive stepper, for ``node_rl.odeint``.

The stepper follows torchdiffeq's step-size rules (``explicit/step_control``), so a served call takes
torchdiffeq's steps; its arithmetic is what makes it faster (``explicit/adaptive_rk``). In float32 at
tight tolerances, where the error estimate is mostly rounding, the steps are torchdiffeq's only as far
as the rounding is: the controller's, the stage sums' and dopri5's interpolant's are torchdiffeq's to
the bit (``explicit/stage_sums``), so a float32 solve makes torchdiffeq's evaluations at its times and
(dopri5; bosh3 interpolates with the cubic Hermite) returns its values. ``odeint_adjoint``'s backward
solve integrates the time's adjoint as torchdiffeq's does (``explicit/adaptive_adjoint``), so its
steps are torchdiffeq's too. A tuple state is joined into one tensor as torchdiffeq joins it, with
torchdiffeq's default norm for it (the largest of the parts' RMS norms) or the user's ``norm`` given
the tuple.

``plan`` serves a call only when every option is one the stepper has, with a value torchdiffeq
would work with; anything else (``step_t``, ``jump_t``, a time ``dtype``, tensor or tuple
tolerances, a complex state, events, callbacks, gradients through ``t``) goes to torchdiffeq.
A failure of a served solve is torchdiffeq's kind of failure, an AssertionError, carrying our
message (``SolverError``'s) as its cause.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Optional

import torch

from ..errors import SolverError
from ..explicit.adaptive_adjoint import AdjointSolve, adjoint_norm, backsolve
from ..explicit.adaptive_rk import AdaptiveRK
from ..explicit.embedded_tableaux import BOSH3, DOPRI5, TSIT5
from ..explicit.served import served
from ..explicit.step_control import StepControl
from .plain_request import as_odeint_returns, flattened, plain_call, split

# torchdiffeq's float32 rounding too: the drop-in takes its steps (explicit/stage_sums).
STEPPERS = {name: AdaptiveRK(pair, torchdiffeq_rounding=True)
            for name, pair in (("dopri5", DOPRI5), ("bosh3", BOSH3), ("tsit5", TSIT5))}


@dataclass
class AdaptiveRequest:
    """A plain adaptive odeint call, flattened as torchdiffeq flattens it."""

    stepper: AdaptiveRK
    method: str
    func: Callable
    y0: torch.Tensor
    t: torch.Tensor
    shapes: Optional[list]
    control: StepControl


def plan(func, y0, t, rtol, atol, method, options, event_fn) -> Optional[AdaptiveRequest]:
    """The request if the in-house stepper serves it (``explicit/served`` decides, after the drop-in's own
    conditions: no events, a method it has, a plain call of one dtype), else None (torchdiffeq serves it)."""
    method = "dopri5" if method is None else method  # torchdiffeq's default
    if event_fn is not None or method not in STEPPERS or not plain_call(func, y0, t, complex_ok=False) or len(t) < 2:
        return None
    states = y0 if isinstance(y0, tuple) else (y0,)
    options = dict(options or {})
    if len({s.dtype for s in states}) != 1 or not served(states[0], t, rtol, atol, options):
        return None
    func, flat_y0, shapes = flattened(func, y0)
    norm = options.pop("norm", None)
    if shapes is not None:
        norm = _tuple_norm(norm, shapes)
    options.pop("dtype", None)
    control = StepControl(rtol=float(rtol), atol=float(atol), norm=norm, **options)
    return AdaptiveRequest(STEPPERS[method], method, func, flat_y0, t, shapes, control)


def integrate(request: AdaptiveRequest):
    """The solution at every ``t``, in torchdiffeq's layout."""
    try:
        outputs, _ = request.stepper.solve(request.func, request.y0, request.t.tolist(), request.control,
                                           method=request.method)
    except SolverError as error:
        raise AssertionError(str(error)) from error
    return as_odeint_returns(torch.stack(outputs), request.t, request.shapes)


def plan_adjoint(func, y0, t, rtol, atol, method, options, event_fn, adjoint_rtol, adjoint_atol, adjoint_method,
                 adjoint_options, adjoint_params) -> Optional[tuple]:
    """``(request, AdjointSolve, params)`` if the in-house stepper serves this ``odeint_adjoint`` call both ways,
    else None. torchdiffeq's defaults: the adjoint takes the forward tolerances and method, and the forward
    options without ``norm``; its norm is torchdiffeq's default adjoint norm, the seminorm or the user's."""
    forward = plan(func, y0, t, rtol, atol, method, options, event_fn)
    if forward is None or (adjoint_params is None and not isinstance(func, torch.nn.Module)):
        return None  # torchdiffeq serves it, or says what is wrong
    method = "dopri5" if method is None else method
    adjoint_method = method if adjoint_method is None else adjoint_method
    if adjoint_method != method and options is not None and adjoint_options is None:
        return None  # torchdiffeq's ValueError: adjoint_options cannot be inferred
    adjoint_rtol = rtol if adjoint_rtol is None else adjoint_rtol
    adjoint_atol = atol if adjoint_atol is None else adjoint_atol
    if adjoint_options is None:
        adjoint_options = {k: v for k, v in (options or {}).items() if k != "norm"}
    adjoint_options = dict(adjoint_options)
    user_norm = adjoint_options.pop("norm", None)
    backward = plan(func, y0, t, adjoint_rtol, adjoint_atol, adjoint_method, adjoint_options, None)
    if backward is None or not (user_norm in (None, "seminorm") or callable(user_norm)):
        return None
    params = tuple(adjoint_params) if adjoint_params is not None else tuple(func.parameters())
    wanted = tuple(p for p in params if p.requires_grad)
    if len(wanted) != len(params) and callable(user_norm):
        return None  # torchdiffeq warns that the norm sees fewer tensors
    if any(p.dtype != forward.y0.dtype or p.is_complex() for p in wanted):
        return None
    split_state = None if forward.shapes is None else (lambda flat: split(flat, (), forward.shapes))
    # The time's adjoint integrated, as torchdiffeq's backward integrates it (adaptive_adjoint says why).
    norm = adjoint_norm(forward.control.norm, forward.y0.shape, wanted, user_norm, split_state=split_state,
                        time_adjoint=True)
    solve = AdjointSolve(forward.stepper, forward.control, backward.stepper, replace(backward.control, norm=norm),
                         method, assertion_errors=True, time_adjoint=True)
    return forward, solve, wanted


def integrate_adjoint(request: AdaptiveRequest, solve: AdjointSolve, params: tuple):
    """``odeint_adjoint``'s solution at every ``t``, in torchdiffeq's layout; gradients from the adjoint pass."""
    try:
        ys, _ = backsolve(solve, request.func, request.y0, request.t.tolist(), params)
    except SolverError as error:
        raise AssertionError(str(error)) from error
    return as_odeint_returns(ys, request.t, request.shapes)


def _tuple_norm(norm, shapes):
    """torchdiffeq's norm of a tuple state: the user's, given the tuple, or the largest RMS of the parts."""
    if norm is None:
        return lambda flat: max(part.abs().pow(2).mean().sqrt() for part in split(flat, (), shapes))
    return lambda flat: norm(split(flat, (), shapes))
