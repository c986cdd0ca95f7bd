"""``odeint``, ``odeint_adjoint`` and ``odeint_event``: torchdiffeq 0.2.5's API, a one-line switch.

The signatures, defaults, method names and results are torchdiffeq's. Where an in-house
stepper gives the same result, it serves the call: the fixed-grid methods (``euler``,
``midpoint``, ``rk4`` as torchdiffeq's 3/8 rule, ``heun2``, ``heun3``) on their grid, with
``step_size`` or ``grid_constructor`` (see ``grid``), and the adaptive ``dopri5`` (the default),
``bosh3`` and ``tsit5`` with torchdiffeq's steps (see ``adaptive``). ``odeint_event`` runs
torchdiffeq's own steps without its wrappers, to the same bits (see ``event``).
Every other call (other methods, adjoints, ``odeint(event_fn=...)``, perturbed or cubic
grids, scipy) goes to torchdiffeq itself, unchanged, so its semantics and its errors are
kept exactly; torchdiffeq is imported when the first such call comes.
``node_rl.solve`` is the library's own API and is unaffected.
"""

from __future__ import annotations

from typing import Any, Callable, Iterable, Mapping, Optional, TypeVar, Union, overload

import torch

from ..backends.real_torchdiffeq import real_torchdiffeq
from ..fields_with_autograd import differentiates_inside
from . import adaptive, event, grid

# What a user's type checker reads (torchdiffeq itself is untyped). The state is a tensor or a tuple of them, and
# the solution has the state's form; with an event, ``(event_t, solution)``; with an event_fn that may be None,
# either. ``func`` takes the state's form too:
# its state parameter is Any so that a field typed for its own tuple (``tuple[Tensor, Tensor]``) is accepted.
State = TypeVar("State", torch.Tensor, tuple[torch.Tensor, ...])
Field = Callable[[torch.Tensor, Any], object]
EventFunction = Callable[[torch.Tensor, Any], torch.Tensor]
Tolerance = Union[float, torch.Tensor]
Options = Optional[Mapping[str, object]]


@overload
def odeint(func: Field, y0: State, t: torch.Tensor, *, rtol: Tolerance = ..., atol: Tolerance = ...,
           method: Optional[str] = ..., options: Options = ..., event_fn: None = ...) -> State: ...


@overload
def odeint(func: Field, y0: State, t: torch.Tensor, *, rtol: Tolerance = ..., atol: Tolerance = ...,
           method: Optional[str] = ..., options: Options = ..., event_fn: EventFunction
           ) -> tuple[torch.Tensor, State]: ...


@overload
def odeint(func: Field, y0: State, t: torch.Tensor, *, rtol: Tolerance = ..., atol: Tolerance = ...,
           method: Optional[str] = ..., options: Options = ..., event_fn: Optional[EventFunction]
           ) -> Union[State, tuple[torch.Tensor, State]]: ...


def odeint(func: Field, y0: State, t: torch.Tensor, *, rtol: Tolerance = 1e-7, atol: Tolerance = 1e-9,
           method: Optional[str] = None, options: Options = None, event_fn: Optional[EventFunction] = None
           ) -> Union[State, tuple[torch.Tensor, State]]:
    """``torchdiffeq.odeint``: integrates ``dy/dt = func(t, y)`` and returns ``y`` at every ``t``.

    ``y0`` is a tensor or a tuple of tensors; ``t`` a 1-D tensor, increasing or decreasing.
    With ``event_fn``, returns ``(event_t, solution)`` as torchdiffeq does. See
    torchdiffeq's documentation for the methods and their options.
    """
    request = grid.plan(func, y0, t, method, options, event_fn)
    if request is not None:
        schedule = grid.schedule(request)
        if schedule is not None:
            return grid.integrate(request, schedule)
    adaptive_request = adaptive.plan(func, y0, t, rtol, atol, method, options, event_fn)
    if adaptive_request is not None:
        return adaptive.integrate(adaptive_request)
    try:
        return real_torchdiffeq().odeint(func, y0, t, rtol=rtol, atol=atol, method=method, options=options,
                                         event_fn=event_fn)
    except RuntimeError as error:
        if not _differentiates_inside(func, y0, t):
            raise
        raise _refusal("odeint", method, "use a method served in-house (dopri5, bosh3, tsit5; euler, midpoint, "
                       "rk4, heun2, heun3 on a plain grid)") from error


@overload
def odeint_adjoint(func: Field, y0: State, t: torch.Tensor, *, rtol: Tolerance = ..., atol: Tolerance = ...,
                   method: Optional[str] = ..., options: Options = ..., event_fn: None = ...,
                   adjoint_rtol: Optional[Tolerance] = ..., adjoint_atol: Optional[Tolerance] = ...,
                   adjoint_method: Optional[str] = ..., adjoint_options: Options = ...,
                   adjoint_params: Optional[Iterable[torch.Tensor]] = ...) -> State: ...


@overload
def odeint_adjoint(func: Field, y0: State, t: torch.Tensor, *, rtol: Tolerance = ..., atol: Tolerance = ...,
                   method: Optional[str] = ..., options: Options = ..., event_fn: EventFunction,
                   adjoint_rtol: Optional[Tolerance] = ..., adjoint_atol: Optional[Tolerance] = ...,
                   adjoint_method: Optional[str] = ..., adjoint_options: Options = ...,
                   adjoint_params: Optional[Iterable[torch.Tensor]] = ...) -> tuple[torch.Tensor, State]: ...


@overload
def odeint_adjoint(func: Field, y0: State, t: torch.Tensor, *, rtol: Tolerance = ..., atol: Tolerance = ...,
                   method: Optional[str] = ..., options: Options = ..., event_fn: Optional[EventFunction],
                   adjoint_rtol: Optional[Tolerance] = ..., adjoint_atol: Optional[Tolerance] = ...,
                   adjoint_method: Optional[str] = ..., adjoint_options: Options = ...,
                   adjoint_params: Optional[Iterable[torch.Tensor]] = ...
                   ) -> Union[State, tuple[torch.Tensor, State]]: ...


def odeint_adjoint(func: Field, y0: State, t: torch.Tensor, *, rtol: Tolerance = 1e-7, atol: Tolerance = 1e-9,
                   method: Optional[str] = None, options: Options = None, event_fn: Optional[EventFunction] = None,
                   adjoint_rtol: Optional[Tolerance] = None, adjoint_atol: Optional[Tolerance] = None,
                   adjoint_method: Optional[str] = None, adjoint_options: Options = None,
                   adjoint_params: Optional[Iterable[torch.Tensor]] = None
                   ) -> Union[State, tuple[torch.Tensor, State]]:
    """``torchdiffeq.odeint_adjoint``: ``odeint`` whose gradients come from the adjoint ODE solved
    backwards, in memory independent of the step count. dopri5, bosh3 and tsit5, forward and backward,
    are served in-house (``adaptive.plan_adjoint`` says when); everything else by torchdiffeq."""
    served = adaptive.plan_adjoint(func, y0, t, rtol, atol, method, options, event_fn, adjoint_rtol, adjoint_atol,
                                   adjoint_method, adjoint_options, adjoint_params)
    if served is not None:
        return adaptive.integrate_adjoint(*served)
    try:
        return real_torchdiffeq().odeint_adjoint(
            func, y0, t, rtol=rtol, atol=atol, method=method, options=options, event_fn=event_fn,
            adjoint_rtol=adjoint_rtol, adjoint_atol=adjoint_atol, adjoint_method=adjoint_method,
            adjoint_options=adjoint_options, adjoint_params=adjoint_params)
    except RuntimeError as error:
        if not _differentiates_inside(func, y0, t):
            raise
        raise ValueError(f"odeint_adjoint: func differentiates inside its forward (torch.autograd.grad), and "
                         f"torchdiffeq's odeint_adjoint, which serves this call (method={method!r}), solves forward "
                         "without gradients; enable them inside func, call odeint, or use dopri5, bosh3 or tsit5 "
                         "with the options served in-house, whose adjoint gives such a field gradients") from error


def odeint_event(func: Field, y0: State, t0: torch.Tensor, *, event_fn: EventFunction, reverse_time: bool = False,
                 odeint_interface: Callable[..., object] = odeint, **kwargs: object) -> tuple[torch.Tensor, State]:
    """``torchdiffeq.odeint_event``: solves from ``t0`` until ``event_fn(t, y)`` crosses zero and
    returns ``(event_t, solution)``, with gradients through the event time (implicit function
    theorem). ``odeint_interface`` is ``odeint`` or ``odeint_adjoint``."""
    request = event.plan(func, y0, t0, event_fn, reverse_time, odeint_interface, kwargs, odeint)
    try:
        if request is not None:
            return event.integrate(request)  # torchdiffeq's own steps, as below
        return real_torchdiffeq().odeint_event(func, y0, t0, event_fn=event_fn, reverse_time=reverse_time,
                                               odeint_interface=odeint_interface, **kwargs)
    except RuntimeError as error:
        if not (isinstance(t0, torch.Tensor) and t0.numel() == 1 and differentiates_inside(func, t0.reshape(()),
                                                                                            y0)):
            raise
        raise _refusal("odeint_event", kwargs.get("method")) from error  # its steps are torchdiffeq's for every method


def _refusal(call: str, method, alternative: str = "") -> ValueError:
    """The one line for a field that differentiates inside, met without gradients in a solve torchdiffeq's
    steps run (``alternative``: what else the user may do)."""
    if torch.is_grad_enabled():
        cause = "on states outside the autograd graph (y0 does not require grad); pass y0.requires_grad_()"
    else:
        cause = "under torch.no_grad(), as called; call it with gradients enabled" + (
            f", {alternative}" if alternative else "")
    return ValueError(f"{call}: func differentiates with respect to y inside its forward (torch.autograd.grad), "
                      f"and torchdiffeq, which serves this call (method={method!r}), evaluates it {cause}, "
                      "or enable gradients inside func")


def _differentiates_inside(func, y0, t) -> bool:
    """Whether torchdiffeq's RuntimeError is a field that differentiates inside it, met without gradients
    (checked at ``t[0]``, with one or two more evaluations, once the call has failed)."""
    return isinstance(t, torch.Tensor) and t.dim() == 1 and len(t) > 0 and differentiates_inside(func, t[0], y0)
