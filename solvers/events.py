"""Events for ``solve(..., event=...)``: each batch row stops (or is marked) where ``g(t, y)`` crosses zero.

Any method works, because the event is found with the method's own solves:

1. **Scan.** The solve runs on the output times plus scan points: for a fixed-step
   method its own step grid (so the scan misses nothing that the steps resolve), for
   an adaptive one ``Event.scan`` evenly spaced points (outputs that adaptive methods
   interpolate, so their steps do not change; the in-house implicit methods land on
   them). ``g`` at consecutive scan points brackets each row's first crossing.
2. **Locate.** Each bracketed row's crossing is found by the Illinois method on
   ``g(tau, y(tau))``, where ``y(tau)`` comes from integrating the bracket's start to
   ``tau`` with the same method: for a fixed grid, one step of length ``tau - a`` (the
   step's own continuation); for an adaptive method, a solve at the same tolerances.
   All rows are solved together in one call: row ``r``'s time is mapped to
   ``a_r + s (tau_r - a_r)`` with ``s`` in ``[0, 1]`` for every row, so even methods
   that share one step size across the batch stop each row at its own time.
3. **Differentiate.** The event state is that solve again, with gradients, in the
   caller's adjoint mode; the event time gets its gradient from the implicit function
   theorem on ``g(tau, y(tau)) = 0``, ``dtau = -dg / (dg/dt + dg/dy . f)``, as
   torchdiffeq's ``odeint_event`` does.

A terminal event holds each fired row at its event state for the outputs after its
event time. The solve itself still runs every row to ``t[-1]`` (rows share the call),
so ``func`` must stay finite past a row's event.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable, Optional

import torch

from .explicit.runge_kutta import budgeted_steps
from .fields_with_autograd import first_evaluation
from .registry import Method, SolveConfig
from .run import run_checked
from .stats import EventRecord
from .torchdiffeq_api.grid import step_size_grid

# Options measured in units of t, meaningless on the bracket's [0, 1]; and the user
# Jacobians, which would need the map's factor (autodiff of the mapped field is exact).
_UNMAPPED_OPTIONS = ("first_step", "max_step", "min_step", "step_t", "jump_t", "jac", "jvp")
MAX_LOCATE_ITERATIONS = 100


@dataclass(frozen=True)
class Event:
    """An event for ``solve(..., event=Event(g, ...))``.

    Attributes:
        fn: ``g(t, y)`` returning one value per batch row (shape ``(B,)`` for a state
            of shape ``(B, ...)``; one value for a state of at most one dimension).
            ``t`` is a 0-d tensor at scan points and a ``(B, 1, ...)`` tensor while an
            event is located.
        direction: ``1`` fires only where ``g`` goes from negative to non-negative,
            ``-1`` only from positive to non-positive, ``0`` either way.
        terminal: the row stops at its event (later outputs hold the event state);
            otherwise the solve is unchanged and the first event is only reported.
        scan: scan points over ``[t[0], t[-1]]`` for adaptive methods; crossings
            closer together than the scan spacing or the step can be missed.
        tol: the event time is located to a bracket of at most this width (default
            ``64 eps max(1, |t[0]|, |t[-1]|)`` in the dtype of ``y0``).
    """

    fn: Callable
    direction: int = 0
    terminal: bool = True
    scan: int = 128
    tol: Optional[float] = None


def as_event(event) -> Event:
    """``event=`` checked: an :class:`Event`, or a bare ``g`` (terminal, either direction)."""
    if not isinstance(event, Event):
        if not callable(event):
            raise TypeError(f"event must be a callable g(t, y) or a node_rl.solvers.Event, got {type(event).__name__}")
        event = Event(event)
    if not callable(event.fn):
        raise TypeError(f"Event.fn must be a callable g(t, y), got {type(event.fn).__name__}")
    if event.direction not in (-1, 0, 1) or isinstance(event.direction, bool):
        raise ValueError(f"Event.direction must be -1, 0 or 1, got {event.direction!r}")
    if not isinstance(event.terminal, bool):
        raise TypeError(f"Event.terminal must be True or False, got {event.terminal!r}")
    if isinstance(event.scan, bool) or not isinstance(event.scan, int) or event.scan < 1:
        raise ValueError(f"Event.scan must be a positive int (scan points for adaptive methods), got {event.scan!r}")
    if event.tol is not None and not (isinstance(event.tol, (int, float)) and math.isfinite(event.tol)
                                      and event.tol > 0):
        raise ValueError(f"Event.tol must be a positive finite number or None, got {event.tol!r}")
    return event


def check_event_request(config: SolveConfig, t: torch.Tensor) -> None:
    if "grid_constructor" in config.options:
        raise ValueError(f"{config.method}: event= cannot be combined with options['grid_constructor']; "
                         "give step_size or options['steps'] instead")
    if t.requires_grad:
        raise ValueError("event= gives gradients through the event times, not through t: pass t.detach()")


def solve_with_event(method: Method, func, y0, t, config: SolveConfig, adjoint, params, event: Event):
    """``(ys, stats)`` with ``stats.event`` an :class:`EventRecord`."""
    rows = Rows(y0)
    scan_t, outputs, scan_config = scan_grid(method, t, config, event.scan)
    ys_scan, stats = run_checked(method, func, y0, scan_t, scan_config, adjoint, params)
    ys = ys_scan[outputs]
    with torch.no_grad():
        g = torch.stack([rows.event_values(event.fn, time, y) for time, y in zip(scan_t, ys_scan)])
        crossing = crossings(g[:-1], g[1:], event.direction)
    fired = crossing.any(0)
    # Each fired row starts from its bracket's left end; the others sit at t[-1] with nothing to do.
    first = torch.where(fired, crossing.int().argmax(0), len(scan_t) - 1)
    start = rows.gather(ys_scan, first)
    if not bool(fired.any()):
        nothing = dict(dtype=t.dtype, device=t.device)
        record = EventRecord(times=torch.full((rows.count,), math.nan, **nothing), fired=fired, states=start,
                             crossings=crossing.sum(0), bracket=torch.zeros(rows.count, **nothing), nfe=0)
        return ys, replace(stats, event=record)
    mapped = MappedBracket(method, func, rows, scan_t[first], bracket_config(method, config))
    with torch.no_grad():
        times, width, nfe = locate(mapped, event, start.detach(), scan_t, first, fired, g, t)
    state, nfe_last = mapped.state_at(start, times, adjoint, params)
    times_out, state = with_time_gradient(event.fn, func, rows, times, state, fired)
    if event.terminal:
        ys = hold_after_event(ys, t, rows, times, fired, state)
    record = EventRecord(times=torch.where(fired, times_out, torch.full_like(times_out, math.nan)), fired=fired,
                         states=state, crossings=crossing.sum(0), bracket=width, nfe=nfe + nfe_last)
    return ys, replace(stats, event=record)


class Rows:
    """The batch rows of a state: ``(B, ...)`` has B rows, a state of at most one dimension has one."""

    def __init__(self, y0: torch.Tensor):
        self.batched = y0.dim() >= 2
        self.count = y0.shape[0] if self.batched else 1
        self.time_shape = (self.count,) + (1,) * (y0.dim() - 1) if self.batched else ()

    def as_times(self, per_row: torch.Tensor) -> torch.Tensor:
        """A ``(B,)`` vector shaped to broadcast against the state."""
        return per_row.reshape(self.time_shape)

    def gather(self, ys: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """Row r of ``ys[index[r]]``, for ys of shape ``(len, *state)``."""
        if not self.batched:
            return ys[int(index[0])]
        return ys[index, torch.arange(self.count, device=ys.device)]

    def event_values(self, fn, t, y) -> torch.Tensor:
        value = fn(t, y)
        if not isinstance(value, torch.Tensor) or value.numel() != self.count:
            shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise ValueError(f"event g(t, y) must return one value per batch row ({self.count}), got {shape}")
        if value.is_complex() or value.dtype == torch.bool:
            raise TypeError(f"event g(t, y) must return real numbers (their sign changes are the events), "
                            f"got {value.dtype}")
        return value.reshape(self.count)


def crossings(before: torch.Tensor, after: torch.Tensor, direction: int) -> torch.Tensor:
    """Per scan interval and row, whether ``g`` crosses zero in ``(before, after]`` the way asked."""
    up = (before < 0) & (after >= 0)
    down = (before > 0) & (after <= 0)
    return up if direction > 0 else down if direction < 0 else up | down


def scan_grid(method: Method, t: torch.Tensor, config: SolveConfig, scan: int):
    """``(scan times, where t sits in them, config to solve them with)``."""
    info = method.info
    times = t.tolist()
    if not info.adaptive and "steps" in info.options:
        # The in-house grid: each output interval's equal steps, solved one step per scan interval.
        points = []
        for ta, tb, n in zip(times, times[1:], budgeted_steps(times, config)):
            points.extend(ta + (tb - ta) * i / n for i in range(1, n))
        options = dict(config.options, steps=1)
        config = replace(config, step_size=None, options=options)
    elif not info.adaptive and config.step_size is not None:
        points = step_size_grid(t, config.step_size)[1:-1].tolist()  # set by t[0], t[-1] and step_size alone
    elif not info.adaptive:
        points = []  # the grid is t itself: more outputs would be more steps
    else:
        points = [times[0] + (times[-1] - times[0]) * i / scan for i in range(1, scan)]
    extra = torch.tensor(points, dtype=t.dtype, device=t.device)
    merged = torch.unique(torch.cat([t, extra]))  # sorted ascending
    if len(t) > 1 and times[0] > times[-1]:
        merged = merged.flip(0)
    if len(t) > 1:
        lo, hi = min(times[0], times[-1]), max(times[0], times[-1])
        merged = merged[(merged >= lo) & (merged <= hi)]
    outputs = torch.tensor([_index(merged, value) for value in t.tolist()], device=t.device)
    return merged, outputs, config


def _index(merged: torch.Tensor, value: float) -> int:
    return int((merged == value).nonzero()[0, 0])


def bracket_config(method: Method, config: SolveConfig) -> SolveConfig:
    """The config for solves across part of one bracket, in the mapped time ``s`` in ``[0, 1]``."""
    options = {key: value for key, value in config.options.items() if key not in _UNMAPPED_OPTIONS}
    if not method.info.adaptive and "steps" in method.info.options:
        options["steps"] = 1
    return replace(config, step_size=None, options=options)


class MappedBracket:
    """Solves each row from its bracket's start ``a_r`` to its own ``tau_r`` in one call.

    The field in ``s`` is ``(tau_r - a_r) f(a_r + s (tau_r - a_r), z)`` on ``s`` in [0, 1]."""

    def __init__(self, method: Method, func, rows: Rows, starts: torch.Tensor, config: SolveConfig):
        self.method, self.func, self.rows, self.config = method, func, rows, config
        self.starts = starts
        self.unit = torch.tensor([0.0, 1.0], dtype=starts.dtype, device=starts.device)

    def state_at(self, start_state: torch.Tensor, taus: torch.Tensor, adjoint=None, params=None):
        """``(y(tau_r) for each row, nfe)``."""
        a = self.rows.as_times(self.starts)
        span = self.rows.as_times(taus.to(a.dtype)) - a
        func = self.func

        def mapped(s, z):
            return func(a + s * span, z) * span

        y, stats = run_checked(self.method, mapped, start_state, self.unit, self.config, adjoint, params)
        return y[-1], stats.nfe


def locate(mapped: MappedBracket, event: Event, start_state, scan_t, first, fired, g, t):
    """The Illinois method on each fired row's bracket: ``(times, bracket widths, nfe)``."""
    rows = mapped.rows
    scan = scan_t.to(torch.float64)
    a, b = scan[first], scan[(first + 1).clamp(max=len(scan_t) - 1)]
    index = torch.arange(rows.count, device=g.device)
    fa = g[first, index].to(torch.float64)
    fb = g[(first + 1).clamp(max=len(scan_t) - 1), index].to(torch.float64)
    tol = event.tol
    if tol is None:
        scale = max(1.0, abs(float(t[0])), abs(float(t[-1])))
        tol = 64 * torch.finfo(start_state.real.dtype if start_state.is_complex() else start_state.dtype).eps * scale
    nfe = 0
    # Rows without an event keep a zero-width bracket at their start.
    b = torch.where(fired, b, a)
    fb = torch.where(fired, fb, torch.zeros_like(fb))
    for _ in range(MAX_LOCATE_ITERATIONS):
        open_rows = fired & ((b - a).abs() > tol) & (fb != 0)
        if not bool(open_rows.any()):
            break
        c = b - fb * (b - a) / (fb - fa)
        outside = ~torch.isfinite(c) | ((c - a) * (c - b) >= 0)
        c = torch.where(outside, 0.5 * (a + b), c)
        c = torch.where(open_rows, c, b)
        state, used = mapped.state_at(start_state, c)
        nfe = nfe + used
        fc = rows.event_values(event.fn, rows.as_times(c.to(state.real.dtype if state.is_complex() else state.dtype)),
                               state).to(torch.float64)
        fc = torch.where(open_rows, fc, fb)
        flip = open_rows & (torch.sign(fc) != torch.sign(fb))
        # Illinois: where the far end is kept again, halve its value so it moves next time.
        a, fa = torch.where(flip, b, a), torch.where(flip, fb, torch.where(open_rows, 0.5 * fa, fa))
        b, fb = c, fc
    # Where g(b) came out exactly zero, b is the root itself.
    width = torch.where(fired & (fb != 0), (b - a).abs(), torch.zeros_like(b))
    return b, width.to(t.dtype), nfe


def with_time_gradient(fn, func, rows: Rows, times, state, fired):
    """The event times and states, with the implicit function theorem's gradient through the times.

    Both are returned unchanged in value; ``times`` gains ``-(dg) / (dg/dt + dg/dy . f)`` and
    ``state`` gains ``f dtau``, exactly to first order."""
    dtype = state.real.dtype if state.is_complex() else state.dtype
    taus = times.to(dtype)
    if not torch.is_grad_enabled():
        return taus, state
    tau_view = rows.as_times(taus.detach())
    with torch.enable_grad():
        t_var = tau_view.clone().requires_grad_(True)
        y_var = state.detach().requires_grad_(True)
        value = rows.event_values(fn, t_var, y_var)
        dt, dy = (torch.autograd.grad(value.sum(), (t_var, y_var), allow_unused=True) if value.requires_grad
                  else (None, None))
    with torch.no_grad():
        # a field that differentiates inside (a Hamiltonian network) is given gradients for this one slope
        _, slope = first_evaluation(func, tau_view, state.detach(), "event")
        rate = torch.zeros(rows.count, dtype=dtype, device=state.device)
        if dt is not None:
            rate = rate + dt.reshape(rows.count) if rows.batched else rate + dt.reshape(1)
        if dy is not None:
            rate = rate + (dy * slope).reshape(rows.count, -1).sum(1).real
        safe = fired & (rate != 0)
    g_attached = rows.event_values(fn, tau_view, state)
    correction = torch.where(safe, -(g_attached - g_attached.detach()) / torch.where(safe, rate, 1.0), 0.0)
    taus_out = taus.detach() + correction
    state_out = state + slope * rows.as_times(correction).to(state.dtype)
    return taus_out, state_out


def hold_after_event(ys, t, rows: Rows, times, fired, state):
    """Terminal events: each fired row's outputs after its event time are its event state."""
    direction = 1.0 if len(t) < 2 or float(t[-1]) >= float(t[0]) else -1.0
    past = ((t.to(torch.float64)[:, None] - times[None, :]) * direction > 0) & fired[None, :]
    mask = past.reshape(len(t), *rows.time_shape) if rows.batched else past.reshape(len(t), *([1] * (ys.dim() - 1)))
    return torch.where(mask, state.unsqueeze(0), ys)
