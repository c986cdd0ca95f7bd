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

This module is the dispatch: one registry Method per torchdiffeq solver, each running
``odeint`` or ``odeint_adjoint`` through ``_run``. The rest lives beside it:
``torchdiffeq_options`` (the options each kind of solver takes, those defaults, their checks),
``torchdiffeq_observer`` (the observer of ``func``) and ``torchdiffeq_errors`` (torchdiffeq's
failures as SolverErrors).
"""

from __future__ import annotations

from dataclasses import replace

import torch

from ..errors import SolverError
from ..fields_with_autograd import differentiates_inside
from ..registry import Method, MethodInfo, SolveConfig
from ..stats import SolveStats
from ..validation import check_adjoint_tolerance, check_outputs_finite, gradient_needed, refuse_dtypes
from .real_torchdiffeq import impl_module, real_torchdiffeq
from .torchdiffeq_errors import STIFF_HINT, raise_translated, raised_inside, with_translated_backward
from .torchdiffeq_observer import (MAX_NON_FINITE_EVALUATIONS, _BudgetExhausted, _NonFiniteAgain, _ObservedAdaptive,
                                   _ObservedFixedGrid, _ObservedFunc)
from .torchdiffeq_options import (_ADAMS_OPTIONS, _ADAPTIVE_OPTIONS, _EXPLICIT_ADAMS_OPTIONS, _FIXED_OPTIONS,
                                  _SCIPY_OPTIONS, DEFAULT_MAX_NFE, DEFAULT_MAX_NUM_STEPS, TIME_GRADIENT_MODES,
                                  _check_options, _kind, _torchdiffeq_kwargs)

# Plain names that mean the torchdiffeq implementation. dopri5 and bosh3 are in-house
# (explicit/adaptive_methods), with torchdiffeq's under their torchdiffeq: names.
PLAIN_NAMES = ("dopri8", "fehlberg2", "adaptive_heun")


def _run(adjoint: bool, func, y0, t, config: SolveConfig, kind: str, **extra):
    """torchdiffeq's odeint (or, with ``adjoint``, odeint_adjoint) on ``func``, observed and with its errors
    translated."""
    torchdiffeq = real_torchdiffeq()
    odeint = torchdiffeq.odeint_adjoint if adjoint else torchdiffeq.odeint
    observer_class = {"adaptive": _ObservedAdaptive, "fixed": _ObservedFixedGrid}.get(kind, _ObservedFunc)
    start, end = float(t.detach()[0]), float(t.detach()[-1])
    max_nfe = config.options.get("max_nfe", DEFAULT_MAX_NFE) if kind == "scipy" else None
    observer = observer_class(func, config.method, 1.0 if end > start else -1.0, start, max_nfe,
                              attach=adjoint)
    kwargs = dict(_torchdiffeq_kwargs(config, kind), **extra)
    try:
        if adjoint:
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
        # (odeint_adjoint's forward solve runs without gradients whatever the call's mode: adjoint.py says so)
        if not adjoint and isinstance(error, RuntimeError) and differentiates_inside(func, t.detach()[0], y0):
            raise ValueError(f"{config.method}: func differentiates with respect to y inside its forward "
                             "(torch.autograd.grad), and torchdiffeq, which runs this solve, evaluates it "
                             + ("under torch.no_grad(), as called; solve with gradients enabled, or use an in-house "
                                "method (dopri5, bosh3, tsit5, rk4, radau5, kvaerno5, ...)"
                                if not torch.is_grad_enabled() else
                                "on states outside the autograd graph; pass y0.requires_grad_()")
                             + ", or enable gradients inside func") from error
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
        return _run(False, func, y0, t, config, kind)

    def backsolve(func, y0, t, config, adjoint_params):
        check(func, y0, config)
        if kind != "fixed":
            check_adjoint_tolerance(config)
        if y0.is_complex() and any(not p.is_complex() for p in adjoint_params):
            raise TypeError(f"{config.method}: torchdiffeq's odeint_adjoint cannot differentiate real parameters "
                            "of a complex state; use adjoint=None or adjoint='checkpoint'")
        return _run(True, func, y0, t, config, kind, adjoint_params=adjoint_params)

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
        time_gradient_modes=TIME_GRADIENT_MODES[kind],
        description=description,
        budget=budget,
    )
    return Method(info=info, integrate=integrate, backsolve=backsolve)


def methods() -> list[Method]:
    """A Method for every torchdiffeq solver, plus the design's plain-name aliases (this imports torchdiffeq)."""
    out = [_make_method(name, cls) for name, cls in impl_module("odeint").SOLVERS.items()]
    by_name = {m.info.name: m for m in out}
    for plain in PLAIN_NAMES:
        prefixed = by_name[f"torchdiffeq:{plain}"]
        out.append(replace(prefixed, info=replace(prefixed.info, name=plain)))
    return out
