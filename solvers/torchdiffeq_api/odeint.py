"""``odeint``, ``odeint_adjoint`` and ``odeint_event``: torchdiffeq 0.2.5's API, a one-line switch.

The signatures, defaults, method names and results are torchdiffeq's. Where an in-house
stepper gives the same result, it serves the call: the fixed-grid methods (``euler``,
``midpoint``, ``rk4`` as torchdiffeq's 3/8 rule, ``heun2``, ``heun3``) on their grid, with
``step_size`` or ``grid_constructor`` (see ``grid``), and the adaptive ``dopri5`` (the default),
``bosh3`` and ``tsit5`` with torchdiffeq's steps (see ``adaptive``).
Every other call (other methods, adjoints, events, perturbed or cubic grids, scipy)
goes to torchdiffeq itself, unchanged, so its semantics and its errors are kept
exactly. ``node_rl.solve`` is the library's own API and is unaffected.
"""

from __future__ import annotations

from ..backends.real_torchdiffeq import real_torchdiffeq
from . import adaptive, grid


def odeint(func, y0, t, *, rtol=1e-7, atol=1e-9, method=None, options=None, event_fn=None):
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
    return real_torchdiffeq().odeint(func, y0, t, rtol=rtol, atol=atol, method=method, options=options,
                                     event_fn=event_fn)


def odeint_adjoint(func, y0, t, *, rtol=1e-7, atol=1e-9, method=None, options=None, event_fn=None,
                   adjoint_rtol=None, adjoint_atol=None, adjoint_method=None, adjoint_options=None,
                   adjoint_params=None):
    """``torchdiffeq.odeint_adjoint``: ``odeint`` whose gradients come from the adjoint ODE solved
    backwards, in memory independent of the step count. dopri5, bosh3 and tsit5, forward and backward,
    are served in-house (``adaptive.plan_adjoint`` says when); everything else by torchdiffeq."""
    served = adaptive.plan_adjoint(func, y0, t, rtol, atol, method, options, event_fn, adjoint_rtol, adjoint_atol,
                                   adjoint_method, adjoint_options, adjoint_params)
    if served is not None:
        return adaptive.integrate_adjoint(*served)
    return real_torchdiffeq().odeint_adjoint(
        func, y0, t, rtol=rtol, atol=atol, method=method, options=options, event_fn=event_fn,
        adjoint_rtol=adjoint_rtol, adjoint_atol=adjoint_atol, adjoint_method=adjoint_method,
        adjoint_options=adjoint_options, adjoint_params=adjoint_params)


def odeint_event(func, y0, t0, *, event_fn, reverse_time=False, odeint_interface=odeint, **kwargs):
    """``torchdiffeq.odeint_event``: solves from ``t0`` until ``event_fn(t, y)`` crosses zero and
    returns ``(event_t, solution)``, with gradients through the event time (implicit function
    theorem). ``odeint_interface`` is ``odeint`` or ``odeint_adjoint``."""
    return real_torchdiffeq().odeint_event(func, y0, t0, event_fn=event_fn, reverse_time=reverse_time,
                                           odeint_interface=odeint_interface, **kwargs)
