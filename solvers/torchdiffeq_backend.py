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
import os
from dataclasses import replace

import torchdiffeq
from torchdiffeq._impl.odeint import SOLVERS as TORCHDIFFEQ_SOLVERS
from torchdiffeq._impl.solvers import AdaptiveStepsizeODESolver

from .errors import SolverError
from .registry import Method, MethodInfo, SolveConfig
from .stats import SolveStats
from .validation import check_derivative, check_numeric_options, check_outputs_finite, gradient_needed

# Options each kind of torchdiffeq solver understands (torchdiffeq 0.2.5).
_ADAPTIVE_OPTIONS = ("norm", "min_step", "max_step", "first_step", "step_t", "jump_t",
                     "safety", "ifactor", "dfactor", "max_num_steps", "dtype")
_FIXED_OPTIONS = ("grid_constructor", "interp", "perturb")
_ADAMS_OPTIONS = _FIXED_OPTIONS + ("implicit", "max_iters", "max_order")
_SCIPY_OPTIONS = ("min_step", "max_step", "solver", "max_nfe")

# torchdiffeq's max_num_steps defaults to 2**31 - 1, which lets a stiff problem run for
# hours: this bound (attempted steps per output interval, as torchdiffeq counts them)
# stops it in about a minute, far above what a non-stiff problem needs at tight
# tolerances (adaptive_heun, order 2, at rtol 1e-7 on t in [0, 10] takes ~63000).
DEFAULT_MAX_NUM_STEPS = 100_000
# scipy_solver goes through solve_ivp, which has no step budget: a bound on evaluations
# of func stands in for one (as for the scipy:* methods).
DEFAULT_MAX_NFE = 200_000
# What a budget message suggests when an explicit method runs out.
STIFF_HINT = "if the problem is stiff, an implicit method (radau5, scipy:BDF) needs far fewer steps"

# Plain names that mean the torchdiffeq implementation (the design's list).
PLAIN_NAMES = ("dopri5", "dopri8", "bosh3", "fehlberg2", "adaptive_heun")


class _BudgetExhausted(Exception):
    """Raised inside the solve when scipy_solver has used up its evaluations of func."""


class _ObservedFunc:
    """Wraps ``func`` for torchdiffeq: counts calls, tracks time, checks the first output.

    A plain class, not an nn.Module, to keep the per-evaluation cost to one
    Python call; parameters reach the adjoint through ``adjoint_params``.
    """

    def __init__(self, func, method: str, direction: float, start: float, max_nfe=None):
        self.func = func
        self.method = method
        self.direction = direction
        self.start = start
        self.max_nfe = max_nfe
        self.accepted_t = None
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
        return dy

    def time_reached(self):
        """The end of the last accepted step where known, else the last (finite) time evaluated.

        A nan step size makes torchdiffeq evaluate at t=nan before it gives up: that is no time reached.
        """
        if self.accepted_t is not None:
            return self.accepted_t
        last = None if self.last_t is None else float(self.last_t.detach())
        return last if last is not None and math.isfinite(last) else self.start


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


def _kind(solver_class) -> str:
    if solver_class.__name__ == "ScipyWrapperODESolver":
        return "scipy"
    if issubclass(solver_class, AdaptiveStepsizeODESolver):
        return "adaptive"
    return "fixed"


def _torchdiffeq_kwargs(config: SolveConfig, kind: str) -> dict:
    options = dict(config.options)
    options.pop("max_nfe", None)  # ours (scipy_solver), not torchdiffeq's
    if kind == "adaptive":
        options.setdefault("max_num_steps", DEFAULT_MAX_NUM_STEPS)
    if config.step_size is not None:
        options["step_size"] = config.step_size
    return dict(rtol=config.rtol, atol=config.atol, method=config.method.split(":")[-1], options=options or None)


def _run(odeint, func, y0, t, config: SolveConfig, kind: str, **extra):
    observer_class = {"adaptive": _ObservedAdaptive, "fixed": _ObservedFixedGrid}.get(kind, _ObservedFunc)
    start, end = float(t.detach()[0]), float(t.detach()[-1])
    max_nfe = config.options.get("max_nfe", DEFAULT_MAX_NFE) if kind == "scipy" else None
    observer = observer_class(func, config.method, 1.0 if end > start else -1.0, start, max_nfe)
    try:
        ys = odeint(observer, y0, t, **_torchdiffeq_kwargs(config, kind), **extra)
    except _BudgetExhausted:
        raise SolverError(config.method, observer.time_reached(),
                          f"evaluation budget exhausted ({max_nfe} evaluations of func); raise options['max_nfe'], "
                          f"or {STIFF_HINT}", budget=True) from None
    except AssertionError as error:
        if not _raised_by_torchdiffeq(error):
            raise  # the user's own assertion inside func
        message = str(error)
        if "underflow" in message:
            raise SolverError(config.method, observer.time_reached(), f"step size underflow ({message})") from error
        if "max_num_steps" in message:
            raise SolverError(config.method, observer.time_reached(),
                              f"step budget exhausted ({message}: torchdiffeq counts attempted steps per output "
                              f"interval); raise options['max_num_steps'], or {STIFF_HINT}", budget=True) from error
        if "non-finite" in message:
            raise SolverError(config.method, observer.time_reached(),
                              "the state became non-finite (nan or inf)") from error
        raise ValueError(f"{config.method}: torchdiffeq rejected the request: {message}") from error
    observer.max_nfe = None  # the budget is the forward solve's; odeint_adjoint calls func again in backward
    if ys.shape[0] != len(t):
        # torchdiffeq's scipy wrapper returns only the times solve_ivp reached.
        raise SolverError(config.method, float(t.detach()[ys.shape[0] - 1]) if ys.shape[0] else None,
                          f"scipy.integrate.solve_ivp stopped early (reached {ys.shape[0]} of {len(t)} times)")
    # Fixed-grid torchdiffeq solvers do not check the state.
    check_outputs_finite(ys, t, config.method)
    steps = None if kind == "scipy" else observer.steps
    rejected = None if kind == "scipy" else observer.rejected
    return ys, SolveStats(nfe=observer.nfe, steps=steps, rejected=rejected)


def _raised_by_torchdiffeq(error: AssertionError) -> bool:
    frame = error.__traceback__
    while frame.tb_next is not None:
        frame = frame.tb_next
    return f"{os.sep}torchdiffeq{os.sep}" in frame.tb_frame.f_code.co_filename


def _make_method(name: str, solver_class) -> Method:
    kind = _kind(solver_class)
    options = {"adaptive": _ADAPTIVE_OPTIONS, "fixed": _FIXED_OPTIONS, "scipy": _SCIPY_OPTIONS}[kind]
    if name in ("implicit_adams", "explicit_adams", "fixed_adams"):
        options = _ADAMS_OPTIONS

    def integrate(func, y0, t, config):
        _check_options(config)
        if kind == "scipy" and gradient_needed(func, t[0], y0):
            raise ValueError(f"{config.method} solves through numpy, so adjoint=None would return no gradient; "
                             "use adjoint='backsolve'")
        return _run(torchdiffeq.odeint, func, y0, t, config, kind)

    def backsolve(func, y0, t, config, adjoint_params):
        _check_options(config)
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
