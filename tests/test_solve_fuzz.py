"""Fuzzing ``node_rl.solve`` with hypothesis, across every registered method.

Random state shapes (empty ones included) and dtypes (float16 to float64, bfloat16,
complex, int, bool), time grids (repeated, non-monotonic, nan, single, empty, 2-d,
other dtypes, lists), tolerances (0, negative, nan, inf, huge, not numbers), step
sizes, options (each method's own keys from ``info(name).options`` with good and bad
values, plus unknown keys), adjoint modes and parameters, vector fields that
return nan, inf, a wrong shape or dtype or a non-tensor, overflow, or raise, and
events (``event=``: a bare ``g`` or an ``Event`` with its direction, terminal flag,
scan and tolerance; a ``g`` of the time, of the state, or always nan; and broken
ones: not callable, bad attributes, a ``g`` returning the wrong count, complex, bool
or a list, or raising). Each part of a call is drawn valid or broken, most calls
breaking none or one, so that the solvers run and not only the input checks. The
property, for every call:

- it returns a finite tensor of shape ``(len(t), *y0.shape)`` and y0's dtype whose
  first row is ``y0`` (for y' = -y with tolerances or steps that make it easy, close
  to the exact solution; and, when it carries a gradient, ``backward`` works or
  raises as below; with an event, ``stats.event`` holds each row's time, nan exactly
  where none fired and otherwise within ``t``'s span, and a finite state at which
  ``g`` is zero to within what the final bracket allows; a ``g = t - c`` event fires
  exactly where its direction lets it, at ``c``; a level event of y' = -y, at its
  exact time; and a terminal row's later outputs are its event state), or
- it raises ``ValueError`` or ``TypeError`` from node_rl's own checks (the innermost
  frame is node_rl's: not an error torch or scipy raised by accident), or a
  ``SolverError``, or
- the field (or a ``jac`` option, or an event's ``g``) raised ``FieldError``, a user
  exception, and that exception came through unchanged: a user's own exception is
  never rewritten (nor wrapped in a SolverError);

and it finishes within ``CALL_SECONDS`` of wall time. Problems are kept small and
non-stiff, fixed-step grids at most a few hundred steps and step-size options at
least 1e-3 (``max_step``, which sets the step count, at least 1e-2), so that a
legitimate call is quick and a slow one is a finding (a request that is merely
large, such as a step size of 1e-9, is not what this looks for; the tolerances
that make a low-order or implicit method crawl are left out in ``calls``).
Fields misbehave from their first evaluation, which is where node_rl checks a
field's output shape and dtype.

The default profile runs 150 examples per method (about 90 s on two busy cores);
``test_solve_fuzz_long`` (``-m slow``) runs 1500 per method. Both are derandomized,
so a run is reproducible. Below the property, one test per problem the fuzzer found.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import time
import traceback

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import node_rl
from node_rl import solvers
from node_rl.solvers import Event, EventRecord, SolverError

CALL_SECONDS = 10.0
METHODS = solvers.available()
NODE_RL_DIRS = tuple(os.path.dirname(module.__file__) + os.sep for module in (node_rl, solvers))
NAN, INF = math.nan, math.inf


class FieldError(RuntimeError):
    """Raised by the fuzz fields (and jac options) that fail: must reach the caller unchanged.

    A RuntimeError on purpose: backends that translate RuntimeErrors must still let it through.
    """


class TimeBoundExceeded(BaseException):
    """Raised from SIGALRM; a BaseException so that no ``except Exception`` on the way can swallow it."""


@contextlib.contextmanager
def time_bound(seconds: float):
    def on_alarm(signum, frame):
        raise TimeBoundExceeded(f"the call took more than {seconds} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


# -- vector fields ---------------------------------------------------------------------------

def _raise(*_):
    raise FieldError("the field failed")


def _other_dtype(t, y):
    return (-y).to(torch.float32 if y.dtype == torch.float64 else torch.float64)


# Fields a user may well write (some fail at run time: nan, inf, overflow) ...
GOOD_FIELDS = {
    "decay": lambda t, y: -y,
    "forced": lambda t, y: -y + torch.cos(t),
    "zero": lambda t, y: torch.zeros_like(y),
    "constant": lambda t, y: torch.ones_like(y),
    # e^20 over two time units: beyond float16, not float32 (a float32 state near its overflow makes
    # scipy's LSODA crawl until its evaluation budget, a bounded but slow end: ~8 s).
    "grows": lambda t, y: 10 * y,
    "nan": lambda t, y: y * NAN,
    "inf": lambda t, y: torch.full_like(y, INF),
    "nan_late": lambda t, y: torch.where(t > 0.25, torch.full_like(y, NAN), -y),
}
# ... and fields that break the contract from their first evaluation.
BAD_FIELDS = {
    "wrong_shape": lambda t, y: torch.ones(*y.shape, 2, dtype=y.dtype),
    "scalar": lambda t, y: torch.tensor(1.0, dtype=y.dtype),
    "wrong_dtype": _other_dtype,
    "list": lambda t, y: y.tolist(),
    "none": lambda t, y: None,
    "number": lambda t, y: 1.0,
    "raises": _raise,
}
FIELDS = {**GOOD_FIELDS, **BAD_FIELDS}
USER_RAISES = {"raises"}


# -- strategies --------------------------------------------------------------------------------
# Each part of a call is drawn valid or broken; most calls break nothing or one part, so
# that the solvers themselves run, and not only the input checks.

ASPECTS = ("y0", "t", "tolerances", "step_size", "options", "adjoint", "params", "event")
FLOATS = [torch.float32, torch.float64]
UNUSUAL_DTYPES = [torch.float16, torch.bfloat16, torch.complex64, torch.complex128]


@st.composite
def initial_states(draw, broken):
    kind = draw(st.sampled_from(["int", "bool", "list", "number", "nan", "inf", "empty"])) if broken else "tensor"
    if kind == "list":
        return [1.0, 2.0]
    if kind == "number":
        return 1.0
    shape = tuple(draw(st.lists(st.integers(1, 3), min_size=0, max_size=3)))
    if kind == "empty":
        shape = tuple(draw(st.lists(st.integers(0, 2), min_size=1, max_size=3).filter(lambda s: 0 in s)))
    dtype = {"int": torch.int64, "bool": torch.bool}.get(
        kind, draw(st.sampled_from(FLOATS * 3 + UNUSUAL_DTYPES)))
    numel = math.prod(shape)
    values = torch.linspace(0.5, 1.5, numel, dtype=torch.float64).reshape(shape) * draw(st.sampled_from([1, -1]))
    if kind in ("nan", "inf") and numel:
        values.view(-1)[0] = NAN if kind == "nan" else INF
    y0 = values.to(dtype)
    if (dtype.is_floating_point or dtype.is_complex) and draw(st.integers(0, 3)) == 0:
        y0.requires_grad_(True)
    return y0


def _time_dtype(y0):
    if isinstance(y0, torch.Tensor) and y0.is_complex():
        return y0.real.dtype
    if isinstance(y0, torch.Tensor) and y0.is_floating_point():
        return y0.dtype
    return torch.float32


@st.composite
def time_grids(draw, y0, broken):
    kinds = (["repeated", "non_monotonic", "nan", "inf", "single", "empty", "2d", "0d", "int", "other_dtype",
              "requires_grad", "string"] if broken else ["increasing"] * 4 + ["decreasing"] * 2 + ["list"])
    kind = draw(st.sampled_from(kinds))
    dtype = _time_dtype(y0)
    start = draw(st.sampled_from([0.0, 0.0, 0.5, -1.0, 2.0]))
    length = draw(st.sampled_from([1.0, 1.0, 0.5, 2.0, 1e-6]))
    points = draw(st.integers(2, 5))
    values = [start + length * i / (points - 1) for i in range(points)]
    if kind == "decreasing":
        values = values[::-1]
    elif kind == "repeated":
        values = values[:1] + values[:-1]
    elif kind == "non_monotonic":
        values = [values[0], values[-1], values[1]]
    elif kind in ("nan", "inf"):
        values[-1] = NAN if kind == "nan" else INF
    elif kind == "single":
        values = values[:1]
    elif kind == "empty":
        values = []
    if kind == "list":
        return values
    if kind == "string":
        return "0 to 1"
    if kind == "2d":
        return torch.tensor([values], dtype=dtype)
    if kind == "0d":
        return torch.tensor(values[0], dtype=dtype)
    if kind == "int":
        return torch.arange(points)
    if kind == "other_dtype":
        return torch.tensor(values, dtype=torch.float64 if dtype != torch.float64 else torch.float32)
    t = torch.tensor(values, dtype=dtype)
    if kind == "requires_grad":
        t.requires_grad_(True)
    return t


GOOD_TOLERANCES = [1e-6, 1e-6, 1e-3, 1e-3, 1e-9, 0.0, 1e10, None]
BAD_TOLERANCES = [-1.0, NAN, INF, "tight", True]
GOOD_STEP_SIZES = [None, None, 0.25, 0.01]  # for fixed-step methods; adaptive ones take None only
BAD_STEP_SIZES = [0.0, -0.1, NAN, INF, "x", True]


def _good_jac(t, y):
    dim = y.shape[-1] if y.ndim >= 2 else y.numel()
    return torch.zeros(*y.shape[:-1], dim, dim, dtype=y.dtype) if y.ndim >= 2 else torch.zeros(dim, dim,
                                                                                               dtype=y.dtype)


STEPS = [1e-3, 0.1, 1.0, 1e9]  # step-size options: never below 1e-3 (see the module docstring)
GOOD_VALUES = {
    "steps": [1, 4, 100],
    "max_steps": [1, 10, 100_000],
    "max_num_steps": [1, 100, 2**31 - 1],
    "max_nfe": [1, 50, 10**6],
    "jac": [_good_jac, _raise],
    "norm": [lambda x: x.abs().max(), lambda x: NAN],
    "step_t": [torch.tensor([0.5]), [0.5]],
    "jump_t": [torch.tensor([0.5]), [0.5]],
    "dtype": [torch.float64, torch.float32],
    "grid_constructor": [lambda func, y0, t: t],
    "interp": ["linear", "cubic"],
    "perturb": [True, False],
    "implicit": [True, False],
    "max_iters": [1, 4],
    "max_order": [1, 4, 12],
    "solver": ["RK45", "LSODA", "BDF", "DOP853"],
    "first_step": STEPS,
    # max_step sets the step count itself: at 1e-3, a thousand steps per unit of time, seconds with an adjoint.
    "max_step": [1e-2, 0.1, 1.0, 1e9],
    "min_step": [0.0, 1e-3, 0.1],
    "safety": [0.9, 0.5, 0.999],
    "ifactor": [10.0, 2.0],
    "dfactor": [0.2, 0.9],
    "factor_min": [0.2, 0.5],
    "factor_max": [10.0, 2.0],
    "pcoeff": [0.0, 0.2],
    "icoeff": [0.2, 1.0],
    "dcoeff": [0.0, 0.2],
}
BAD_VALUES = {
    "steps": [0, 2.5], "max_steps": [0, -1], "max_num_steps": [0, 2**40], "max_nfe": [0, 2.5],
    "jac": [lambda t, y: torch.zeros(1), "not callable"], "norm": ["x"], "step_t": ["x"], "jump_t": ["x"],
    "dtype": ["x"], "grid_constructor": ["x"], "interp": ["x"], "solver": ["nope"], "max_iters": [0],
    "max_order": [0], "first_step": [0.0, -1.0, NAN], "max_step": [0.0, -1.0, NAN], "min_step": [-1.0, NAN],
    "safety": [1.0, 2.0, 1e9, 0.0], "ifactor": [0.5, 1.0], "dfactor": [1.0, 5.0], "factor_min": [1.0, 5.0],
    "factor_max": [1.0, 0.5], "pcoeff": [-1.0], "icoeff": [-1.0], "dcoeff": [-1.0],
}
GENERIC_BAD_VALUES = [None, True, -1, 0, 2**40, -1.0, NAN, INF, "x", [1], {}]


@st.composite
def option_dicts(draw, name, broken):
    keys = list(solvers.info(name).options)
    if broken:
        kind = draw(st.sampled_from(["unknown", "value", "value", "not a dict"]))
        if kind == "not a dict":
            return [("steps", 4)]
        if kind == "unknown" or not keys:
            return {draw(st.sampled_from(["bogus", "rtol", "Steps"])): 1}
        key = draw(st.sampled_from(keys))
        return {key: draw(st.sampled_from(BAD_VALUES.get(key, []) + GENERIC_BAD_VALUES))}
    if draw(st.integers(0, 2)) == 0:
        return None
    chosen = draw(st.lists(st.sampled_from(keys), max_size=3, unique=True)) if keys else []
    return {key: draw(st.sampled_from(GOOD_VALUES.get(key, [None]))) for key in chosen}


# Events are drawn as data (``make_event`` builds them once y0 and t are known), so that a failing
# case prints readably. A valid one where an integer up to EVENT_ODDS comes out 1, a broken one where
# "event" is among the broken aspects: hypothesis favours the bound, so about one call in seven draws a
# valid event (at least 11 of the 150 for every method) and one in twenty a broken one. Not more:
# locating an event costs solves of its own.
EVENT_ODDS = 16
VALID_EVENTS = ["time", "time", "level", "level", "nan"]
BROKEN_EVENTS = ["not_callable", "fn_not_callable", "direction", "terminal", "scan", "tol", "wrong_count",
                 "complex", "bool", "list", "raises"]
BAD_EVENT_ATTRIBUTES = {"direction": [2, True, 0.5], "terminal": ["yes", 1, None], "scan": [0, -1, 2.5, True],
                        "tol": [0.0, -1.0, NAN, INF, "x"]}
LEVEL = 0.6  # a level event fires where a row's first component reaches LEVEL times its start


@st.composite
def events(draw, broken):
    kind = draw(st.sampled_from(BROKEN_EVENTS if broken else VALID_EVENTS))
    spec = dict(kind=kind, bare=draw(st.integers(0, 3)) == 0, direction=draw(st.sampled_from([0, 1, -1])),
                terminal=draw(st.booleans()), scan=draw(st.sampled_from([1, 8, 128])),
                tol=draw(st.sampled_from([None, None, 1e-3])), at=draw(st.sampled_from([0.3, 0.61, 1.0])))
    if kind in BAD_EVENT_ATTRIBUTES:  # an Event whose g is a time event, with this one attribute broken
        spec.update(bare=False, **{kind: draw(st.sampled_from(BAD_EVENT_ATTRIBUTES[kind]))})
    return spec


def _rows(y) -> int:
    return y.shape[0] if y.dim() >= 2 else 1


def _first(y, rows):
    """Each row's first component, real: ``(rows,)``."""
    return y.reshape(rows, -1)[:, 0].real


def _per_row(value, rows):
    """``g``'s values from a 0-d time (scan points) or a ``(B, 1, ...)`` one (while locating)."""
    value = value.reshape(-1)
    return value.expand(rows) if value.numel() == 1 else value.reshape(rows)


def event_crossing_time(t, at: float) -> float:
    """``c`` of a time event ``g = t - c``: a fraction ``at`` of the way through ``t`` (its end, for 1)."""
    if isinstance(t, list) and len(t) >= 2 or isinstance(t, torch.Tensor) and t.dim() == 1 and len(t) >= 2:
        start, end = float(t[0]), float(t[-1])
        if math.isfinite(start) and math.isfinite(end):
            return end if at == 1.0 else start + at * (end - start)
    return 0.3


def make_event(spec, y0, t):
    """``(what to pass as event=, the g in it, or None)``."""
    kind = spec["kind"]
    if kind == "not_callable":
        return "g", None
    if kind == "fn_not_callable":
        return Event(3), None
    crossing = event_crossing_time(t, spec["at"])
    valid_y0 = isinstance(y0, torch.Tensor) and y0.numel() and (y0.is_floating_point() or y0.is_complex())
    level = LEVEL * _first(y0.detach(), _rows(y0)) if valid_y0 else None

    def g(time, y):
        rows = _rows(y)
        if kind == "level":
            return _first(y, rows) - level.to(y.real.dtype)
        if kind == "nan":
            return torch.full((rows,), NAN, dtype=y.real.dtype)
        if kind == "wrong_count":
            return torch.zeros(rows + 1, dtype=y.real.dtype)
        if kind == "complex":
            return torch.zeros(rows, dtype=torch.complex64)
        if kind == "bool":
            return torch.zeros(rows, dtype=torch.bool)
        if kind == "list":
            return [0.0] * rows
        if kind == "raises":
            raise FieldError("the event function failed")
        return _per_row(time - crossing, rows)  # "time", and the Events with a broken attribute

    if spec["bare"]:
        return g, g
    return Event(g, direction=spec["direction"], terminal=spec["terminal"], scan=spec["scan"], tol=spec["tol"]), g


@st.composite
def calls(draw, name):
    record = solvers.info(name)
    broken = set(draw(st.lists(st.sampled_from(ASPECTS), max_size=draw(st.sampled_from([0, 0, 0, 1, 1, 2])))))
    y0 = draw(initial_states("y0" in broken))
    tolerances = BAD_TOLERANCES if "tolerances" in broken else GOOD_TOLERANCES
    if record.adaptive and 0 < record.order <= 3:
        # Orders 2-3 at rtol 1e-9 take tens of thousands of steps: slow, not wrong.
        tolerances = [value for value in tolerances if value != 1e-9]
    step_sizes = BAD_STEP_SIZES if "step_size" in broken else (GOOD_STEP_SIZES if not record.adaptive else [None])
    if "step_size" in broken and record.adaptive:
        step_sizes = step_sizes + [0.25]
    modes = ["bogus"] if "adjoint" in broken else [None, None, None, "backsolve", "checkpoint"]
    adjoint = draw(st.sampled_from(modes))
    if "params" in broken:
        params = draw(st.sampled_from(["bare", "numbers"]))
    else:
        params = draw(st.sampled_from(["empty", "weight"] if adjoint == "backsolve" else ["none", "none", "weight"]))
    wanted = "event" in broken or draw(st.integers(1, EVENT_ODDS)) == 1
    event = draw(events("event" in broken)) if wanted else None
    if event is not None and record.adaptive and (adjoint == "checkpoint" or record.implicit):
        # Slow, not wrong, at the default scan of 128: checkpoint solves each scan interval on its own
        # (torchode:dopri5, a batch of three: 1200 evaluations, against 56), and the in-house implicit
        # methods step to every scan point. A short scan keeps these quick.
        event.update(bare=False, scan=min(event["scan"], 8))
    kwargs = dict(rtol=draw(st.sampled_from(tolerances)), atol=draw(st.sampled_from(tolerances)),
                  step_size=draw(st.sampled_from(step_sizes)), adjoint=adjoint,
                  options=draw(option_dicts(name, "options" in broken)),
                  # stats.event is what the event checks read: mostly asked for.
                  return_stats=draw(st.sampled_from([True, True, True, False]) if event else st.booleans()))
    for key in ("rtol", "atol"):
        if kwargs[key] is None:
            del kwargs[key]
    field = draw(st.sampled_from(sorted(GOOD_FIELDS) * 3 + sorted(BAD_FIELDS)))
    rtol = kwargs.get("rtol", 1e-7)
    half = isinstance(y0, torch.Tensor) and y0.dtype in (torch.float16, torch.bfloat16)
    if (field == "grows" and record.adaptive and isinstance(rtol, float) and not half
            and (rtol == 0.0 or rtol < 1e-3 and (record.order <= 3 or record.implicit))):
        # A state growing to e^20 at tight tolerances is slow, bounded, not wrong: at rtol 1e-6, 15000 steps of
        # adaptive_heun (9 s on two busy cores), or kvaerno3's gradient through 220 implicit steps (5 s); with
        # a purely absolute tolerance, below what the dtype resolves, bosh3 crawls to its step budget (a minute).
        # (Not in half precision, where rtol 0 fails at once, but 1e-3 makes torchode crawl for 90 s.)
        kwargs["rtol"] = 1e-3
    if half and field == "grows" and record.backend == "torchode":
        # A finding left to the torchode backend (the slow profile's): a float16 state grown past 1e4 is a few
        # ulps from rtol 1e-3, and torchode rejects and retries to its step budget, 100000 steps in 90 s.
        field = "forced"
    if record.adaptive and 0 < record.order <= 3 and rtol == 0.0 and "atol" not in kwargs:
        # rtol 0 leaves solve's default atol, 1e-9, alone: the filtered tolerance above, by another way.
        kwargs["atol"] = 1e-6
    return dict(name=name, y0=y0, t=draw(time_grids(y0, "t" in broken)), field=field, params=params, kwargs=kwargs,
                event=event)


# -- the property ------------------------------------------------------------------------------

def _ours(error: BaseException) -> bool:
    """Whether the innermost frame of ``error``'s traceback is node_rl's own code."""
    frames = traceback.extract_tb(error.__traceback__)
    return bool(frames) and frames[-1].filename.startswith(NODE_RL_DIRS)


def _wraps_field_error(error: BaseException) -> bool:
    seen = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        if isinstance(error, FieldError):
            return True
        error = error.__cause__ or error.__context__
    return False


def _acceptable(error: BaseException, user_raises: bool) -> bool:
    if type(error) is FieldError:
        return user_raises
    if _wraps_field_error(error):
        return False  # the user's exception was rewritten
    if isinstance(error, SolverError):
        return True
    return isinstance(error, (ValueError, TypeError)) and _ours(error)


def _weighted(base, weight):
    """``base`` times a parameter (a field with something to differentiate); other outputs as they are."""
    def field(t, y):
        out = base(t, y)
        if isinstance(out, torch.Tensor) and (out.is_floating_point() or out.is_complex()):
            return out * weight.to(out.real.dtype)
        return out
    return field


def run_call(case) -> tuple[str | None, str]:
    """One call of ``solve`` as ``case`` describes: (None if it kept the contract, else what went
    wrong; how it ended: "returned" or the exception's class name)."""
    name, y0, t, kwargs = case["name"], case["y0"], case["t"], dict(case["kwargs"])
    weight = torch.tensor(0.5, dtype=torch.float64, requires_grad=True)
    base = FIELDS[case["field"]]
    field = base if case["params"] != "weight" else _weighted(base, weight)
    kwargs["adjoint_params"] = {"none": None, "empty": (), "weight": (weight,), "bare": weight,
                                "numbers": [1, 2]}[case["params"]]
    options = kwargs.get("options")
    user_raises = case["field"] in USER_RAISES or (isinstance(options, dict) and options.get("jac") is _raise)
    g = None
    if case["event"] is not None:
        kwargs["event"], g = make_event(case["event"], y0, t)
        user_raises = user_raises or case["event"]["kind"] == "raises"
    try:
        with time_bound(CALL_SECONDS):
            out = node_rl.solve(field, y0, t, name, **kwargs)
            ys, stats = out if kwargs["return_stats"] else (out, None)
            problem = _check_result(ys, stats, y0, t, kwargs["return_stats"]) or _check_accuracy(case, ys)
            if problem is None and g is not None and stats is not None:
                problem = _check_event(case, g, field, ys, stats.event, y0, t)
            if problem is None and ys.requires_grad:
                loss = (ys.real if ys.is_complex() else ys).double().sum()
                if g is not None and stats is not None and stats.event.times.requires_grad:
                    # Through the event times too: the implicit function theorem's gradient.
                    loss = loss + torch.nan_to_num(stats.event.times).double().sum()
                loss.backward()
    except TimeBoundExceeded as error:
        return f"hang: {error}", "hang"
    except BaseException as error:  # noqa: B036 - every exception is judged here
        if _acceptable(error, user_raises):
            return None, type(error).__name__
        where = traceback.extract_tb(error.__traceback__)[-1]
        return f"{type(error).__name__}: {str(error)[:300]} (raised at {where.filename}:{where.lineno})", "broke"
    return problem, "returned"


def _check_result(ys, stats, y0, t, return_stats) -> str | None:
    if not isinstance(ys, torch.Tensor):
        return f"returned {type(ys).__name__}, not a tensor"
    expected = (len(t), *y0.shape)
    if tuple(ys.shape) != expected:
        return f"returned shape {tuple(ys.shape)}, expected {expected}"
    if ys.dtype != y0.dtype:
        return f"returned dtype {ys.dtype} for a y0 of {y0.dtype}"
    if not bool(torch.isfinite(ys).all()):
        return "returned non-finite values"
    if not torch.equal(ys[0].detach(), y0.detach()):
        return "ys[0] is not y0"
    if return_stats and not all(hasattr(stats, key) for key in ("nfe", "steps", "rejected")):
        return f"stats {stats!r} lack nfe/steps/rejected"
    return None


# torchdiffeq 0.2.5's explicit_adams is inaccurate, its fehlberg2 runs errors of about 100 x rtol, and
# its dopri8 interpolates outputs with a low-order polynomial (18% off after a large first step): see
# docs/solvers.md (Methods, Which one).
NOT_CHECKED_FOR_ACCURACY = {"torchdiffeq:explicit_adams", "fehlberg2", "torchdiffeq:fehlberg2", "dopri8",
                            "torchdiffeq:dopri8"}


def _check_accuracy(case, ys) -> str | None:
    """For y' = -y (times the weight) with tolerances or steps that make it easy: the exact solution.

    Catches results that are finite but wrong, such as a complex state that lost its
    imaginary part. Loose on purpose (a tenth of the state's size).
    """
    y0, t, event = case["y0"], case["t"], case["event"]
    rate = _checked_decay_rate(case)
    if rate is None or event is not None and (event["bare"] or event["terminal"]):
        return None  # a terminal event holds rows at their event states: _check_event looks at those
    times = torch.as_tensor(t, dtype=torch.float64)
    decay = torch.exp(-rate * (times - times[0])).reshape(-1, *([1] * y0.ndim))
    exact = y0.detach().to(torch.complex128 if y0.is_complex() else torch.float64) * decay
    error = float((ys.detach().to(exact.dtype) - exact).abs().max())
    if error > 0.1 * max(1.0, float(y0.detach().abs().max())):
        return f"y' = -y solved with an error of {error:.3g}"
    return None


def _checked_decay_rate(case) -> float | None:
    """The rate of y' = -rate y where the call solves it with tolerances or steps that make it easy, else None."""
    name, y0, kwargs = case["name"], case["y0"], case["kwargs"]
    record = solvers.info(name)
    if case["field"] != "decay" or name in NOT_CHECKED_FOR_ACCURACY or y0.dtype not in (
            torch.float32, torch.float64, torch.complex64, torch.complex128):
        return None
    options = kwargs.get("options") or {}
    if record.adaptive:
        if kwargs.get("rtol", 1e-7) > 1e-3 or kwargs.get("atol", 1e-9) > 1e-3 or "norm" in options:
            return None
    elif not (kwargs.get("step_size") == 0.01 or options.get("steps") == 100):
        return None
    return 0.5 if case["params"] == "weight" else 1.0


def _check_event(case, g, field, ys, record, y0, t) -> str | None:
    """What ``stats.event`` must hold for the event ``case["event"]`` (see the module docstring)."""
    if not isinstance(record, EventRecord):
        return f"stats.event is {type(record).__name__}, not an EventRecord"
    spec, rows = case["event"], _rows(y0)
    times, fired, states = record.times.detach(), record.fired, record.states.detach()
    for key, value in (("times", times), ("fired", fired), ("crossings", record.crossings),
                       ("bracket", record.bracket)):
        if tuple(value.shape) != (rows,):
            return f"stats.event.{key} has shape {tuple(value.shape)}, expected ({rows},)"
    if fired.dtype != torch.bool or states.shape != y0.shape or states.dtype != y0.dtype:
        return f"stats.event: fired {fired.dtype}, states {tuple(states.shape)} {states.dtype} for y0 {y0.dtype}"
    if not torch.equal(torch.isnan(times), ~fired):
        return f"event times {times.tolist()} are not nan exactly where no row fired ({fired.tolist()})"
    if not bool(torch.isfinite(states).all()) or bool((record.crossings < fired.int()).any()):
        return f"event states not finite, or a fired row without a crossing: {record}"
    direction, terminal = (0, True) if spec["bare"] else (spec["direction"], spec["terminal"])  # a bare g's defaults
    grid = torch.as_tensor(t, dtype=torch.float64)
    forward = float(grid[-1]) > float(grid[0])
    slack = 256 * torch.finfo(y0.real.dtype).eps * max(1.0, float(grid.abs().max()))
    bracket = record.bracket.detach().to(torch.float64)
    at = times.to(torch.float64)
    if bool(fired.any()) and (float(at[fired].min()) < float(grid.min()) - slack
                              or float(at[fired].max()) > float(grid.max()) + slack):
        return f"event times {times.tolist()} outside t's span [{float(grid.min())}, {float(grid.max())}]"
    kind = spec["kind"]
    if kind == "nan" and bool(fired.any()):
        return "an event whose g is always nan fired"
    if kind == "time":
        # g = t - c is monotone in t: every row fires, at c, where the sign change between the ends is
        # one the direction lets through; none fires otherwise.
        native = t if isinstance(t, torch.Tensor) else torch.tensor(t, dtype=y0.real.dtype)  # as solve takes it
        ends = [float(_per_row(g(end, y0.detach()), rows)[0]) for end in native[[0, -1]]]
        up, down = ends[0] < 0 <= ends[1], ends[0] > 0 >= ends[1]
        expected = up if direction > 0 else down if direction < 0 else up or down
        if not bool((fired == expected).all()):
            return f"a time event (g {ends[0]} -> {ends[1]}, direction {direction}) fired {fired.tolist()}"
        c = event_crossing_time(t, spec["at"])
        if expected and bool(((at - c).abs() > bracket + slack).any()):
            return f"a time event located at {times.tolist()}, expected {c} (brackets {bracket.tolist()})"
    if kind == "level" and bool(fired.any()):
        # g at the event state is zero but for what the final bracket leaves: |g| <~ |dg/dt| bracket.
        with torch.no_grad():
            t_rows = times.to(y0.real.dtype).reshape((rows,) + (1,) * (y0.dim() - 1) if y0.dim() >= 2 else ())
            value = g(t_rows, states).to(torch.float64)
            rate = _first(field(t_rows, states), rows).to(torch.float64)
        allowed = 4 * rate.abs() * bracket + slack * _first(states, rows).abs().to(torch.float64).clamp(min=1.0)
        if bool((value.abs() > allowed)[fired].any()):
            return f"g at the event states is {value.tolist()}, beyond what the brackets allow ({allowed.tolist()})"
    rate = _checked_decay_rate(case)
    if kind == "level" and rate is not None:
        # The first component, y0 e^(-rate (t - t0)), reaches LEVEL y0 after log(1 / LEVEL) / rate going
        # forward (never going backward): falling through the level where y0 > 0, rising where y0 < 0.
        exact = float(grid[0]) + math.log(1 / LEVEL) / rate
        falls = float(_first(y0.detach(), rows)[0]) > 0
        expected = forward and exact < float(grid[-1]) and (direction == 0 or (direction < 0) == falls)
        if abs(exact - float(grid[-1])) > 1e-3:  # an event at the very end can go either way
            if not bool((fired == expected).all()):
                return f"the level event of y' = -y fired {fired.tolist()}, expected {expected} (at t={exact})"
            if expected and bool(((at - exact).abs() > 1e-2).any()):
                return f"the level event of y' = -y located at {times.tolist()}, exactly {exact}"
    if terminal:
        # Each fired row's outputs after its event time hold its event state, bit for bit.
        sign = 1.0 if forward else -1.0
        for row in fired.nonzero().flatten().tolist():
            for k in ((grid - at[row]) * sign > 0).nonzero().flatten().tolist():
                out, held = (ys[k, row], states[row]) if y0.dim() >= 2 else (ys[k], states)
                if not torch.equal(out.detach(), held):
                    return f"terminal event: row {row} at t={float(grid[k])} is not held at its event state"
    return None


FUZZ = dict(deadline=None, derandomize=True, database=None, print_blob=True,
            suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])


def _fuzz(name, examples):
    @settings(max_examples=examples, **FUZZ)
    @given(case=calls(name))
    def check(case):
        problem, _ = run_call(case)
        assert problem is None, f"{name}: {problem}\ncase: {case}"

    check()


@pytest.mark.parametrize("name", METHODS)
def test_solve_fuzz(name):
    _fuzz(name, examples=150)


@pytest.mark.slow
@pytest.mark.parametrize("name", METHODS)
def test_solve_fuzz_long(name):
    _fuzz(name, examples=1500)


# -- what the fuzzer found, one example each (all failed on 10fb283) --------------------------

F64 = torch.float64
T01 = torch.tensor([0.0, 1.0], dtype=F64)


def decay(t, y):
    return -y


def test_found_scipy_dropped_the_imaginary_part_of_a_complex_state():
    # scipy:LSODA returned a finite, wrong result (|error| 0.96 for y' = i y); the torch-free
    # backends now refuse complex states, the others integrate them.
    with pytest.raises(TypeError, match="cannot integrate a torch.complex128 state"):
        node_rl.solve(lambda t, y: 1j * y, torch.ones(2, dtype=torch.complex128), T01, "scipy:LSODA")
    ys = node_rl.solve(lambda t, y: 1j * y, torch.ones(2, dtype=torch.complex128), T01, "dopri5")
    assert abs(complex(ys[-1, 0]) - complex(math.cos(1), math.sin(1))) < 1e-6


@pytest.mark.parametrize("name, dtype", [("torchode:tsit5", torch.complex64), ("radau5", torch.float16),
                                         ("backward_euler", torch.bfloat16), ("dopri5", torch.float16),
                                         ("torchdiffeq:scipy_solver", torch.bfloat16), ("scipy:BDF", torch.float16)])
def test_found_dtypes_a_backend_cannot_handle_are_refused_up_front(name, dtype):
    # Were raw torch/numpy errors (torchode, radau5, scipy_solver), or a step-size underflow at t=0 (dopri5).
    with pytest.raises(TypeError, match=f"cannot integrate a {dtype} state"):
        node_rl.solve(decay, torch.ones(2, dtype=dtype), torch.tensor([0.0, 1.0], dtype=_time_dtype(
            torch.ones(1, dtype=dtype))), name)


@pytest.mark.parametrize("name, options, message", [
    ("dopri5", {"safety": 1.0}, r"options\['safety'\] must be below 1"),  # rejections that never end
    ("dopri5", {"dfactor": 1.0}, r"options\['dfactor'\] must be below 1"),
    ("bosh3", {"ifactor": 1.0}, r"options\['ifactor'\] must be above 1"),  # a tiny first step that never grows
    ("torchode:dopri5", {"factor_min": 1.0}, r"options\['factor_min'\] must be below 1"),
    ("torchdiffeq:implicit_adams", {"max_order": 1}, r"options\['max_order'\] must be an int from 2 to 12"),
    ("torchdiffeq:explicit_adams", {"implicit": True}, r"does not take options \['implicit'\]"),
    ("dopri5", {"norm": "rms"}, r"options\['norm'\] must be callable"),
])
def test_found_options_that_cannot_work_are_refused(name, options, message):
    # Were crawls until the step budget, or raw errors from inside torchdiffeq (IndexError, TypeError).
    with pytest.raises(ValueError if "callable" not in message else TypeError, match=message):
        node_rl.solve(decay, torch.ones(2, dtype=F64), T01, name, options=options)


def test_found_torchdiffeq_errors_are_ours_and_say_so():
    with pytest.raises(ValueError, match="torchdiffeq:euler: torchdiffeq rejected the request: step_size and "
                                         "grid_constructor are mutually exclusive"):
        node_rl.solve(decay, torch.ones(2, dtype=F64), T01, "torchdiffeq:euler", step_size=0.1,
                      options={"grid_constructor": lambda func, y0, t: t})
    with pytest.raises(TypeError, match=r"options\['norm'\] must return a real 0-d tensor"):
        node_rl.solve(decay, torch.ones(2, dtype=F64), T01, "dopri5", options={"norm": lambda x: 1.0})
    with pytest.raises(TypeError, match="must return a tensor, got NoneType"):  # was an AttributeError
        node_rl.solve(lambda t, y: None, torch.ones(2, dtype=F64), T01, "torchdiffeq:scipy_solver")


def test_found_a_batch_with_min_step_failed_once_its_first_row_finished():
    # torchode's dt_min also flags rows that have finished (their step is clamped to 0), which
    # stopped the whole batch; node_rl now checks the step size itself.
    rates = torch.tensor([[1.0], [10.0], [100.0]], dtype=F64)
    ys = node_rl.solve(lambda t, y: -rates * y, torch.ones(3, 1, dtype=F64), torch.linspace(0, 1, 4, dtype=F64),
                       "torchode:dopri5", rtol=1e-8, atol=1e-10, options={"min_step": 1e-12})
    torch.testing.assert_close(ys[-1, :, 0], torch.exp(-rates[:, 0]), rtol=1e-6, atol=1e-9)


def test_found_torchode_crawled_after_its_step_size_underflowed():
    # torchode has no underflow check: near a blow-up its step shrank below the resolution of t and
    # it ran to "infinite norm" or its step budget; now it stops as a step-size underflow.
    with pytest.raises(SolverError, match="step size underflow") as caught:
        node_rl.solve(lambda t, y: y * y, torch.ones(2, 1, dtype=F64), torch.tensor([0.0, 2.0], dtype=F64),
                      "torchode:tsit5")
    assert caught.value.finite


def test_found_radau5_crawled_when_func_overflows_just_ahead_of_the_state():
    # y' = 60 y in float32 reaches 5.7e36, above which 60 y overflows: every longer step failed and
    # radau5 crept on until its step budget (100000 attempts, about a minute).
    start = time.perf_counter()
    with pytest.raises(SolverError, match="func returned a non-finite value"):
        node_rl.solve(lambda t, y: 60 * y, torch.tensor([0.5]), torch.tensor([-1.0, 1.0]), "radau5", rtol=1e-6,
                      atol=1e-3)
    assert time.perf_counter() - start < 30


def test_found_scipy_crawled_on_a_func_that_keeps_returning_inf():
    with pytest.raises(SolverError, match="returned nan or inf 1000 times"):
        node_rl.solve(lambda t, y: torch.full_like(y, math.inf), torch.ones(2, dtype=F64), torch.tensor(
            [-1.0, 1.0], dtype=F64), "torchdiffeq:scipy_solver", rtol=1e10, atol=1e-3)


def test_found_scipy_in_float32_could_not_meet_rtol_1e7():
    # func is evaluated in float32, whose values cannot give 1e-7: BDF crawled for 45 s to its
    # evaluation budget on this stiff problem. rtol is now at least 100 eps of y0's dtype, as in radau5.
    ys = node_rl.solve(lambda t, y: -1e6 * (y - torch.cos(t)), torch.zeros(2), torch.linspace(0, 1, 3), "scipy:BDF",
                       options={"max_nfe": 20_000})
    assert abs(float(ys[-1, 0]) - math.cos(1.0)) < 1e-4


def test_found_scipy_first_step_longer_than_the_interval():
    ys = node_rl.solve(decay, torch.ones(2, dtype=F64), T01, "scipy:Radau", options={"first_step": 1e9})
    assert abs(float(ys[-1, 0]) - math.exp(-1)) < 1e-5  # was scipy's own ValueError


def test_found_scipy_solver_returned_y0_off_by_rounding():
    y0 = torch.linspace(0.5, 1.5, 18, dtype=F64).reshape(3, 3, 2)
    assert torch.equal(node_rl.solve(decay, y0, torch.tensor([0.5, 0.0], dtype=F64), "torchdiffeq:scipy_solver")[0],
                       y0)


def test_found_backsolve_of_a_field_that_ignores_the_state():
    # odeint_adjoint differentiates func's output by y: a constant field had no graph (a RuntimeError).
    y0 = torch.ones(2, dtype=F64, requires_grad=True)
    ys = node_rl.solve(lambda t, y: torch.ones_like(y), y0, T01, "torchdiffeq:rk4", step_size=0.1,
                       adjoint="backsolve", adjoint_params=())
    ys.sum().backward()
    assert torch.equal(y0.grad, torch.full_like(y0, 2.0))


def test_found_backsolve_requests_that_failed_only_in_the_backward_pass_are_refused():
    weight = torch.tensor(0.5, dtype=F64, requires_grad=True)
    with pytest.raises(TypeError, match="cannot differentiate real parameters of a complex state"):
        node_rl.solve(lambda t, y: 1j * y * weight, torch.ones(2, dtype=torch.complex128, requires_grad=True), T01,
                      "dopri5", adjoint="backsolve", adjoint_params=(weight,))
    for name in ("dopri5", "torchode:tsit5", "torchdiffeq:scipy_solver"):
        # The adjoint state starts at zero, where a purely relative tolerance cannot be met.
        with pytest.raises(ValueError, match="needs atol > 0"):
            node_rl.solve(decay, torch.ones(2, dtype=F64, requires_grad=True), T01, name, rtol=1e-6, atol=0.0,
                          adjoint="backsolve", adjoint_params=())


def test_found_a_user_exception_from_jac_was_rewritten_by_scipy():
    def jac(t, y):
        raise FieldError("my jacobian failed")

    with pytest.raises(FieldError, match="my jacobian failed"):  # was SolverError("scipy BDF failed: ...")
        node_rl.solve(decay, torch.ones(2, dtype=F64), T01, "scipy:BDF", options={"jac": jac})


def test_found_torchode_tolerances_beyond_float16():
    with pytest.raises(ValueError, match="beyond the range of the state's dtype torch.float16"):
        node_rl.solve(decay, torch.ones(2, dtype=torch.float16), torch.tensor([0.0, 1.0], dtype=torch.float16),
                      "torchode:dopri5", rtol=1e10, atol=1e10)


def test_found_torchdiffeq_first_step_selection_fails_on_a_complex_state():
    # torchdiffeq 0.2.5 makes a complex tensor where it needs a real one (a zero field, huge atol).
    with pytest.raises(TypeError, match=r"give options=\{'first_step': h\}"):
        node_rl.solve(lambda t, y: torch.zeros_like(y), torch.ones(2, dtype=torch.complex64), torch.tensor(
            [0.0, 1.0]), "dopri5", rtol=1e-3, atol=1e10)
    ys = node_rl.solve(lambda t, y: torch.zeros_like(y), torch.ones(2, dtype=torch.complex64), torch.tensor(
        [0.0, 1.0]), "dopri5", rtol=1e-3, atol=1e10, options={"first_step": 0.1})
    assert torch.equal(ys[-1], torch.ones(2, dtype=torch.complex64))
