"""Every torchdiffeq method behind the registry, results unchanged.

``solve(func, y0, t, "torchdiffeq:<name>", ...)`` calls ``torchdiffeq.odeint``
with the same arguments, so it returns exactly what odeint returns. The only
addition is a thin observer around ``func`` that counts evaluations, remembers
the last time reached (for error messages) and checks the first output, and
torchdiffeq's own step callbacks for the accepted/rejected counts.

Two defaults differ from odeint's, so that no solve runs unbounded: adaptive methods
get ``max_num_steps=100000`` (torchdiffeq's own option, which counts attempted steps
per output interval; its own default is 2**31 - 1), and ``scipy_solver`` gets
``max_nfe=200000``, a bound on evaluations of ``func`` (solve_ivp has none).
"""

from __future__ import annotations

import math
from dataclasses import replace

import torch
import torchdiffeq
from torchdiffeq._impl.odeint import SOLVERS as TORCHDIFFEQ_SOLVERS
from torchdiffeq._impl.solvers import AdaptiveStepsizeODESolver

from ..errors import SolverError
from ..registry import Method, MethodInfo, SolveConfig
from ..stats import SolveStats
from .torchdiffeq_errors import STIFF_HINT, raise_translated, raised_inside, with_translated_backward
from ..validation import (all_finite, check_adjoint_tolerance, check_derivative, check_numeric_options,
                         check_outputs_finite, gradient_needed, refuse_dtypes)

# Options each kind of torchdiffeq solver understands (torchdiffeq 0.2.5).
_ADAPTIVE_OPTIONS = ("norm", "min_step", "max_step", "first_step", "step_t", "jump_t",
                     "safety", "ifactor", "dfactor", "max_num_steps", "dtype")
_FIXED_OPTIONS = ("grid_constructor", "interp", "perturb")
_ADAMS_OPTIONS = _FIXED_OPTIONS + ("implicit", "max_iters", "max_order")
# explicit_adams fixes implicit=False itself (passing it again is a TypeError in torchdiffeq).
_EXPLICIT_ADAMS_OPTIONS = _FIXED_OPTIONS + ("max_iters", "max_order")
_SCIPY_OPTIONS = ("min_step", "max_step", "solver", "max_nfe")

# torchdiffeq's max_num_steps defaults to 2**31 - 1, which lets a stiff problem run for
# hours: this bound (attempted steps per output interval, as torchdiffeq counts them)
# stops it in about a minute, far above what a non-stiff problem needs at tight
# tolerances (adaptive_heun, order 2, at rtol 1e-7 on t in [0, 10] takes ~63000).
DEFAULT_MAX_NUM_STEPS = 100_000
# scipy_solver goes through solve_ivp, which has no step budget: a bound on evaluations
# of func stands in for one (as for the scipy:* methods).
DEFAULT_MAX_NFE = 200_000

# Plain names that mean the torchdiffeq implementation (the design's list).
PLAIN_NAMES = ("dopri5", "dopri8", "bosh3", "fehlberg2", "adaptive_heun")


class _BudgetExhausted(Exception):
    """Raised inside the solve when scipy_solver has used up its evaluations of func."""


# scipy_solver: solve_ivp shrinks its step when func returns nan/inf (LSODA even carries on
# with a non-finite state), so a field that keeps doing so makes it crawl until the
# evaluation budget; this many non-finite evaluations end the solve instead.
MAX_NON_FINITE_EVALUATIONS = 1000


class _NonFiniteAgain(Exception):
    """Raised inside the solve when scipy_solver's func has returned nan/inf too often."""


class _ObservedFunc:
    """Wraps ``func`` for torchdiffeq: counts calls, tracks time, checks the first output.

    A plain class, not an nn.Module, to keep the per-evaluation cost to one
    Python call; parameters reach the adjoint through ``adjoint_params``.
    """

    def __init__(self, func, method: str, direction: float, start: float, max_nfe=None, attach=False):
        self.func = func
        self.method = method
        self.attach = attach
        self.direction = direction
        self.start = start
        self.max_nfe = max_nfe
        self.accepted_t = None
        self.non_finite = 0
        self.nfe = 0
        self.steps = 0
        self.rejected = 0
        self.last_t = None
        self._checked = False

    def __call__(self, t, y):
        self.nfe += 1
        if self.max_nfe is not None and self.nfe > self.max_nfe:
            raise _BudgetExhausted()
        self.last_t = t
        dy = self.func(t, y)
        if not self._checked:
            check_derivative(dy, y, self.method)
            self._checked = True
        if self.max_nfe is not None and not all_finite(dy):
            self.non_finite += 1
            if self.non_finite > MAX_NON_FINITE_EVALUATIONS:
                raise _NonFiniteAgain()
        if self.attach and not dy.requires_grad and y.requires_grad:
            # odeint_adjoint differentiates dy by y: a field that depends on neither y nor
            # a parameter (a function of t, a constant) would have no graph to go through.
            dy = dy + 0 * y
        return dy

    def time_reached(self):
        """The end of the last accepted step where known, else the last (finite) time evaluated.

        A nan step size makes torchdiffeq evaluate at t=nan before it gives up: that is no time reached.
        """
        if self.accepted_t is not None:
            return self.accepted_t
        last = None if self.last_t is None else float(self.last_t.detach())
        return last if last is not None and math.isfinite(last) else self.start

    def begin_backward(self):
        """odeint_adjoint's backward solve begins (with_translated_backward says so)."""

    def backward_time_reached(self):
        """How far the backward solve got: unknown, except for the adaptive methods."""
        return None


class _ObservedFixedGrid(_ObservedFunc):
    def callback_step(self, t0, y0, dt):
        self.steps += 1


class _ObservedAdaptive(_ObservedFunc):
    def time_reached(self):
        """The end of the last accepted step; the start while none was accepted."""
        return self.start if self.accepted_t is None else self.accepted_t

    def callback_accept_step(self, t0, y0, dt):
        # torchdiffeq hands over the real t0 but dt of its (possibly negated) time axis.
        self.steps += 1
        self.accepted_t = float(t0.detach()) + self.direction * float(dt.detach())

    def callback_reject_step(self, t0, y0, dt):
        self.rejected += 1

    def begin_backward(self):
        self.backward_t = None

    def backward_time_reached(self):
        """The end of the backward solve's last accepted step; before one, its start (the forward's end)."""
        return self.accepted_t if self.backward_t is None else self.backward_t

    def callback_accept_step_adjoint(self, t0, y0, dt):
        # The backward solve runs against the forward direction, on its own (negated) time axis.
        self.backward_t = float(t0.detach()) - self.direction * float(dt.detach())


def _check_options(config: SolveConfig) -> None:
    options = config.options
    check_numeric_options(config.method, options, positive=("first_step", "max_step", "safety", "ifactor", "dfactor"),
                          non_negative=("min_step",))
    for key in ("max_num_steps", "max_nfe"):
        if key in options:
            value = options[key]
            # torchdiffeq keeps max_num_steps as an int32 tensor.
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value < 2 ** 31:
                raise ValueError(f"{config.method}: options[{key!r}] must be a positive int below 2**31, "
                                 f"got {value!r}")
    # Values torchdiffeq accepts but cannot work with: a step that never shrinks after a
    # rejection (dfactor >= 1) or never grows (ifactor <= 1), or a safety factor of 1 or
    # more (rejected steps shrink ever less, approaching an error ratio of 1 from above),
    # retries or crawls until the budget; max_order 1 leaves the Adams history empty (an
    # IndexError inside).
    limits = {"safety": (lambda v: v < 1, "below 1"), "ifactor": (lambda v: v > 1, "above 1"),
              "dfactor": (lambda v: v < 1, "below 1")}
    for key, (within, allowed) in limits.items():
        if key in options and not within(options[key]):
            raise ValueError(f"{config.method}: options[{key!r}] must be {allowed}, got {options[key]!r}")
    for key, low, high in (("max_order", 2, 12), ("max_iters", 1, None)):
        value = options.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < low
                                  or (high is not None and value > high)):
            allowed = f"an int from {low} to {high}" if high is not None else f"an int >= {low}"
            raise ValueError(f"{config.method}: options[{key!r}] must be {allowed}, got {value!r}")
    for key in ("norm", "grid_constructor"):
        if key in options and not callable(options[key]):
            raise TypeError(f"{config.method}: options[{key!r}] must be callable, got {type(options[key]).__name__}")


def _kind(solver_class) -> str:
    if solver_class.__name__ == "ScipyWrapperODESolver":
        return "scipy"
    if issubclass(solver_class, AdaptiveStepsizeODESolver):
        return "adaptive"
    return "fixed"


def _checked_norm(norm, method: str):
    """A user norm, held to returning a real number (torchdiffeq fails obscurely otherwise)."""
    def checked(tensor):
        value = norm(tensor)
        if not isinstance(value, torch.Tensor) or value.numel() != 1 or value.is_complex():
            raise TypeError(f"{method}: options['norm'] must return a real 0-d tensor, got "
                            f"{type(value).__name__ if not isinstance(value, torch.Tensor) else tuple(value.shape)}")
        return value.reshape(())
    return checked


def _torchdiffeq_kwargs(config: SolveConfig, kind: str) -> dict:
    options = dict(config.options)
    options.pop("max_nfe", None)  # ours (scipy_solver), not torchdiffeq's
    if "norm" in options:
        options["norm"] = _checked_norm(options["norm"], config.method)
    if kind == "adaptive":
        options.setdefault("max_num_steps", DEFAULT_MAX_NUM_STEPS)
    if config.step_size is not None:
        options["step_size"] = config.step_size
    return dict(rtol=config.rtol, atol=config.atol, method=config.method.split(":")[-1], options=options or None)


def _run(odeint, func, y0, t, config: SolveConfig, kind: str, **extra):
    observer_class = {"adaptive": _ObservedAdaptive, "fixed": _ObservedFixedGrid}.get(kind, _ObservedFunc)
    start, end = float(t.detach()[0]), float(t.detach()[-1])
    max_nfe = config.options.get("max_nfe", DEFAULT_MAX_NFE) if kind == "scipy" else None
    observer = observer_class(func, config.method, 1.0 if end > start else -1.0, start, max_nfe,
                              attach=odeint is torchdiffeq.odeint_adjoint)
    kwargs = dict(_torchdiffeq_kwargs(config, kind), **extra)
    try:
        if odeint is torchdiffeq.odeint_adjoint:
            ys = with_translated_backward(lambda y0, t: odeint(observer, y0, t, **kwargs), y0, t,
                                          extra["adjoint_params"], config.method, observer)
        else:
            ys = odeint(observer, y0, t, **kwargs)
    except _NonFiniteAgain:
        raise SolverError(config.method, observer.time_reached(),
                          f"func returned nan or inf {MAX_NON_FINITE_EVALUATIONS} times, and "
                          "scipy.integrate.solve_ivp cannot get past") from None
    except _BudgetExhausted:
        raise SolverError(config.method, observer.time_reached(),
                          f"evaluation budget exhausted ({max_nfe} evaluations of func); raise options['max_nfe'], "
                          f"or {STIFF_HINT}", budget=True) from None
    except (ValueError, TypeError, IndexError, RuntimeError) as error:
        if kind == "scipy" and raised_inside(error, ("scipy", "numpy")):
            # solve_ivp giving up, e.g. on nan values (func's, which the diagnosis then names).
            raise SolverError(config.method, observer.time_reached(),
                              f"scipy.integrate.solve_ivp failed: {error}") from error
        if not raised_inside(error, ("torchdiffeq",)):
            raise  # the user's own error inside func, or ours
        if isinstance(error, RuntimeError) and y0.is_complex():
            # torchdiffeq 0.2.5's first-step selection makes a complex tensor where it needs a
            # real one when the state and derivative are tiny against atol.
            raise TypeError(f"{config.method}: torchdiffeq failed on the complex state ({error}); "
                            "give options={'first_step': h} to skip its first-step selection") from error
        if isinstance(error, RuntimeError):
            raise
        raise ValueError(f"{config.method}: torchdiffeq rejected the request: {error}") from error
    except AssertionError as error:
        raise_translated(error, config.method, observer.time_reached())
    observer.max_nfe = None  # the budget is the forward solve's; odeint_adjoint calls func again in backward
    # The last time evaluated can be a view of a fixed grid's times: held by odeint_adjoint's graph, it would
    # keep memory that grows with the steps (error messages of the solve, its only use, are past).
    observer.last_t = None
    if ys.shape[0] != len(t):
        # torchdiffeq's scipy wrapper returns only the times solve_ivp reached.
        raise SolverError(config.method, float(t.detach()[ys.shape[0] - 1]) if ys.shape[0] else None,
                          f"scipy.integrate.solve_ivp stopped early (reached {ys.shape[0]} of {len(t)} times)")
    if kind == "scipy":
        # solve_ivp returns y(t[0]) from its interpolant, off by rounding: ys[0] is y0 itself.
        ys = torch.cat([y0.unsqueeze(0).to(ys.dtype), ys[1:]])
    # Fixed-grid torchdiffeq solvers do not check the state.
    check_outputs_finite(ys, t, config.method)
    steps = None if kind == "scipy" else observer.steps
    rejected = None if kind == "scipy" else observer.rejected
    return ys, SolveStats(nfe=observer.nfe, steps=steps, rejected=rejected)


def _make_method(name: str, solver_class) -> Method:
    kind = _kind(solver_class)
    options = {"adaptive": _ADAPTIVE_OPTIONS, "fixed": _FIXED_OPTIONS, "scipy": _SCIPY_OPTIONS}[kind]
    if name in ("implicit_adams", "fixed_adams"):
        options = _ADAMS_OPTIONS
    if name == "explicit_adams":
        options = _EXPLICIT_ADAMS_OPTIONS

    def check(func, y0, config):
        _check_options(config)
        if kind == "scipy":
            refuse_dtypes(config.method, y0, ("complex", torch.float16, torch.bfloat16),
                          "its scipy solvers run on numpy, which has no bfloat16, most have no complex support, "
                          "and func in half precision is too coarse for their error control")
        if kind == "adaptive":
            refuse_dtypes(config.method, y0, (torch.float16, torch.bfloat16),
                          "torchdiffeq's step-size control underflows in float16 and crawls in bfloat16, whose "
                          "values cannot meet its tolerances")

    def integrate(func, y0, t, config):
        check(func, y0, config)
        if kind == "scipy" and gradient_needed(func, t[0], y0, config.method):
            raise ValueError(f"{config.method} solves through numpy, so adjoint=None would return no gradient; "
                             "use adjoint='backsolve'")
        return _run(torchdiffeq.odeint, func, y0, t, config, kind)

    def backsolve(func, y0, t, config, adjoint_params):
        check(func, y0, config)
        if kind != "fixed":
            check_adjoint_tolerance(config)
        if y0.is_complex() and any(not p.is_complex() for p in adjoint_params):
            raise TypeError(f"{config.method}: torchdiffeq's odeint_adjoint cannot differentiate real parameters "
                            "of a complex state; use adjoint=None or adjoint='checkpoint'")
        return _run(torchdiffeq.odeint_adjoint, func, y0, t, config, kind, adjoint_params=adjoint_params)

    # torchdiffeq's scipy wrapper goes through numpy: only its adjoint gives gradients, and a
    # plain solve is refused where a gradient is visibly wanted (see integrate).
    adjoint_modes = (None, "backsolve") if kind == "scipy" else (None, "backsolve", "checkpoint")
    description = f"torchdiffeq's {name}" + (" (scipy.integrate through torchdiffeq)" if kind == "scipy" else "")
    if "adams" in name:
        description += "; multistep with functional iteration, not for stiff problems"
    if name == "explicit_adams":
        description += "; inaccurate in torchdiffeq 0.2.5 (its error grows as the step shrinks)"
    budget = {"adaptive": ("max_num_steps", DEFAULT_MAX_NUM_STEPS), "scipy": ("max_nfe", DEFAULT_MAX_NFE)}.get(kind)
    info = MethodInfo(
        name=f"torchdiffeq:{name}",
        backend="torchdiffeq",
        order=int(getattr(solver_class, "order", 0) or 0),
        adaptive=kind != "fixed",
        adjoint_modes=adjoint_modes,
        options=options,
        time_gradient_modes=() if kind == "scipy" else (None, "backsolve"),
        description=description,
        budget=budget,
    )
    return Method(info=info, integrate=integrate, backsolve=backsolve)


def methods() -> list[Method]:
    """A Method for every torchdiffeq solver, plus the design's plain-name aliases."""
    out = [_make_method(name, cls) for name, cls in TORCHDIFFEQ_SOLVERS.items()]
    by_name = {m.info.name: m for m in out}
    for plain in PLAIN_NAMES:
        prefixed = by_name[f"torchdiffeq:{plain}"]
        out.append(replace(prefixed, info=replace(prefixed.info, name=plain)))
    return out
