"""``odeint_event`` run by torchdiffeq's own Runge-Kutta steps, with the bookkeeping around them left out: the
event times, states and gradients are torchdiffeq's, bit for bit.

torchdiffeq 0.2.5 solves ``odeint_event`` with ``odeint(..., event_fn=...)``: it steps until the event changes
sign, bisects the last step's interpolant for the crossing, and reroutes the state's gradient to the event time
(the implicit function theorem). A quarter of its tensor operations do neither (5,800 of 23,100 on the
bench's eight bounces, backward pass included): its checks of the call run twice, the field and the event sit
in ``nn.Module`` wrappers that cut the flat state into views at every call, and each of the some thirty
bisection steps per event is about thirty operations on 0-d times, among them an assertion that waits for
its own value.

Here the steps are torchdiffeq's (``_adaptive_step``: the same operations, so the same autograd graph), its
interpolation of the event state, its ``ImplicitFnGradientRerouting`` and its layout of the solution; what
changes no value is what goes:

- the field and the event see a tuple state as slices of the flat one (a view only where a part's shape
  differs from its slice's), with no module calls;
- the bisection runs on Python floats, which round exactly as float64 tensors do (so float64 times and states
  only), and reads the event's sign once per evaluation;
- the call is checked once, and the event evaluated twice at the start (torchdiffeq: five times), once at
  each later state.

``plan`` serves the call torchdiffeq's bouncing-ball example makes: ``odeint_interface`` node_rl's ``odeint``
or torchdiffeq's, forward time, a CPU float64 state (a tensor or a tuple of them) and ``t0`` of one element,
float tolerances, one of torchdiffeq's adaptive Runge-Kutta methods, and options that its solver takes as
given. Everything else goes to torchdiffeq's ``odeint_event``, as does every call under a torchdiffeq other
than 0.2.5, whose internals this follows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from importlib import metadata
from typing import Callable, Optional

import torch

from ..backends.real_torchdiffeq import impl_module
from ..fields_with_autograd import first_evaluation
from .plain_request import has_callbacks

# The options torchdiffeq's adaptive Runge-Kutta solvers take, besides a float64 time dtype.
SOLVER_OPTIONS = ("norm", "first_step", "min_step", "max_step", "step_t", "jump_t", "safety", "ifactor", "dfactor",
                  "max_num_steps")
_NUMBER = (int, float)


@dataclass
class EventRequest:
    """A served ``odeint_event`` call, as it was made."""

    func: Callable
    event_fn: Callable
    y0: object  # the caller's tensor or tuple
    t0: torch.Tensor
    method: str
    rtol: float
    atol: float
    options: dict


def _forward_ok(start: float) -> bool:
    """torchdiffeq solves from ``t0`` to ``t0 + 1``, asserting that the two times increase."""
    return math.isfinite(start) and start + 1.0 > start


@lru_cache(maxsize=1)
def _torchdiffeq_followed() -> bool:
    return metadata.version("torchdiffeq") == "0.2.5"


def plan(func, y0, t0, event_fn, reverse_time, odeint_interface, kwargs, plain_odeint) -> Optional[EventRequest]:
    """The request if it is served here, else None (torchdiffeq's ``odeint_event`` serves it)."""
    if reverse_time is not False or not callable(event_fn) or not callable(func) or has_callbacks(func):
        return None
    if any(key not in ("rtol", "atol", "method", "options") for key in kwargs):
        return None
    rtol, atol = kwargs.get("rtol", 1e-7), kwargs.get("atol", 1e-9)
    if not all(isinstance(tol, _NUMBER) and not isinstance(tol, bool) for tol in (rtol, atol)):
        return None
    states = y0 if isinstance(y0, tuple) else (y0,)
    if not states or not all(isinstance(s, torch.Tensor) and s.dtype == torch.float64 and s.device.type == "cpu"
                             for s in states):
        return None
    if not (isinstance(t0, torch.Tensor) and t0.dtype == torch.float64 and t0.device.type == "cpu"
            and t0.numel() == 1 and _forward_ok(float(t0.detach()))):
        return None
    options = kwargs.get("options")
    options = {} if options is None else options
    if not isinstance(options, dict) or any(key not in SOLVER_OPTIONS for key in options):
        return None
    method = kwargs.get("method")
    method = "dopri5" if method is None else method  # torchdiffeq's default
    if not _torchdiffeq_followed():
        return None
    solvers = impl_module("odeint").SOLVERS
    runge_kutta = impl_module("rk_common").RKAdaptiveStepsizeODESolver
    if not (isinstance(method, str) and method in solvers and issubclass(solvers[method], runge_kutta)):
        return None
    if odeint_interface is not plain_odeint and odeint_interface is not impl_module("odeint").odeint:
        return None
    return EventRequest(func, event_fn, y0, t0, method, rtol, atol, dict(options))


class TupleState:
    """The parts of a flat state, as the caller's tuple: slices, viewed only where the shape differs."""

    def __init__(self, shapes):
        self.pieces, start = [], 0
        for shape in shapes:
            end = start + shape.numel()
            self.pieces.append((start, end, None if tuple(shape) == (end - start,) else shape))
            start = end

    def parts(self, flat: torch.Tensor) -> tuple:
        return tuple(flat[start:end] if shape is None else flat[start:end].view(shape)
                     for start, end, shape in self.pieces)


class Field:
    """``func`` as torchdiffeq's solver calls it (``perturb=`` and the step callbacks), on the flat state."""

    def __init__(self, func, state: Optional[TupleState], time_dtype: torch.dtype):
        self.func, self.state, self.time_dtype = func, state, time_dtype
        self.decided = False  # whether a graph-free call has shown how func must be called without gradients
        misc = impl_module("misc")
        self.perturb, self.nextafter = misc.Perturb, misc._nextafter

    def _call(self, t, y):
        # The gradient rerouting's backward evaluates func once with gradients off (torchdiffeq's too): a field
        # that differentiates inside is given them there, as every graph-free solve of node_rl's gives them.
        if not self.decided and not torch.is_grad_enabled():
            self.decided = True
            self.func, slope = first_evaluation(self.func, t, y, "odeint_event")
            return slope
        return self.func(t, y)

    def __call__(self, t, y, *, perturb=None):
        t = t.to(self.time_dtype)
        if perturb is self.perturb.NEXT:
            t = self.nextafter(t, t + 1)
        elif perturb is self.perturb.PREV:
            t = self.nextafter(t, t - 1)
        if self.state is None:
            return self._call(t, y)
        slopes = self._call(t, self.state.parts(y))
        return torch.cat([s if isinstance(s, torch.Tensor) and s.dim() == 1 else s.reshape(-1) for s in slopes])

    @staticmethod
    def callback_step(t0, y0, dt):
        pass

    callback_accept_step = callback_reject_step = callback_step


class EventSign:
    """torchdiffeq's combined event, ``min(g(t, y) * sign(g(t0, y0)))``, on the flat state."""

    def __init__(self, event_fn, state: Optional[TupleState], initial_signs: torch.Tensor):
        self.event_fn, self.state, self.initial_signs = event_fn, state, initial_signs

    def __call__(self, t, y):
        value = self.event_fn(t, y if self.state is None else self.state.parts(y))
        return torch.min(value * self.initial_signs)

    def sign(self, t, y) -> float:
        """The sign of the combined event (nan where it is nan), as torch.sign gives it; in the caller's grad
        mode, where torchdiffeq evaluates it (an event that differentiates inside needs it)."""
        value = self(t, y)
        value = float(value.detach() if value.requires_grad else value)
        return 1.0 if value > 0 else -1.0 if value < 0 else value


def integrate(request: EventRequest):
    """``(event_t, solution)`` as torchdiffeq's ``odeint_event`` returns them."""
    odeint_module, misc = impl_module("odeint"), impl_module("misc")
    y0, t0 = request.y0, request.t0
    t = torch.cat([t0.reshape(-1), t0.reshape(-1).detach() + 1.0])
    with torch.no_grad():
        initial_signs = torch.sign(request.event_fn(t[0], y0))
    shapes = [part.shape for part in y0] if isinstance(y0, tuple) else None
    state = TupleState(shapes) if shapes is not None else None
    flat_y0 = torch.cat([part.reshape(-1) for part in y0]) if shapes is not None else y0
    field = Field(request.func, state, flat_y0.dtype)
    event = EventSign(request.event_fn, state, initial_signs)
    options = dict(request.options)
    norm = options.pop("norm", misc._mixed_norm if shapes is not None else misc._rms_norm)
    if shapes is not None:
        user_norm = norm
        norm = lambda flat: user_norm(state.parts(flat))  # noqa: E731  (torchdiffeq's norm of the tuple)
    solver = odeint_module.SOLVERS[request.method](func=field, y0=flat_y0, rtol=request.rtol, atol=request.atol,
                                                   norm=norm, **options)
    start = t[0].to(solver.y0.device, solver.dtype)
    solver._before_integrate(start.reshape(-1))
    event_t, y1 = advance_until_event(solver, event)
    solution = torch.stack([solver.y0, y1], dim=0)
    event_t = event_t.to(t)
    # torchdiffeq's layout and gradient rerouting, operation for operation (so the graph is its own).
    if shapes is not None:
        solution = misc._flat_to_shape(solution, (len(t),), shapes)
        state_t = torch.cat([s[-1].reshape(-1) for s in solution])
    else:
        state_t = solution[-1]
    event_t, state_t = odeint_module.ImplicitFnGradientRerouting.apply(field, event, event_t, state_t)
    if shapes is not None:
        state_t = misc._flat_to_shape(state_t, (), shapes)
        return event_t, tuple(torch.cat([s[:-1], s_t[None]], dim=0) for s, s_t in zip(solution, state_t))
    return event_t, torch.cat([solution[:-1], state_t[None]], dim=0)


def advance_until_event(solver, event: EventSign):
    """torchdiffeq's ``_advance_until_event``: steps until the event's sign changes, then bisects that step."""
    rk_state = solver.rk_state
    sign0 = event.sign(rk_state.t1, rk_state.y1)
    if sign0 == 0:
        return rk_state.t1, rk_state.y1
    budget, steps = int(solver.max_num_steps), 0
    sign = sign0
    while sign == sign0:
        assert steps < budget, 'max_num_steps exceeded ({}>={})'.format(steps, solver.max_num_steps)
        rk_state = solver.rk_state = solver._adaptive_step(rk_state)
        steps += 1
        sign = event.sign(rk_state.t1, rk_state.y1)
    return find_event(rk_state, sign0, event, solver.atol)


def find_event(rk_state, sign0: float, event: EventSign, tol: torch.Tensor):
    """torchdiffeq's ``find_event`` on the step's interpolant: the same bisection, in Python floats."""
    interp_evaluate = impl_module("interp")._interp_evaluate
    with torch.no_grad():
        iterations = int(torch.ceil(torch.log((rk_state.t1 - rk_state.t0) / tol) / math.log(2.0)).long())
        step_start, step_end = float(rk_state.t0), float(rk_state.t1)
        first, *rest = [c.detach() for c in rk_state.interp_coeff]
        a, b = step_start, step_end
        time = rk_state.t1.detach()
        for _ in range(iterations):
            mid = (b + a) / 2.0
            x = (mid - step_start) / (step_end - step_start)
            y_mid, power = first + rest[0] * x, x
            for coefficient in rest[1:]:
                power = power * x
                y_mid = y_mid + coefficient * power
            if event.sign(torch.full((), mid, dtype=time.dtype), y_mid) == sign0:
                a = mid
            else:
                b = mid
        event_t = torch.full((), (a + b) / 2.0, dtype=time.dtype)
    return event_t, interp_evaluate(rk_state.interp_coeff, rk_state.t0, rk_state.t1, event_t)
