"""Input checks for ``solve``: bad input fails before any work, with a message
that says what was wrong and what is allowed."""

from __future__ import annotations

import math
from numbers import Real
from typing import Optional

import torch

from .errors import SolverError
from .registry import ADJOINT_MODES, MethodInfo


def all_finite(x: torch.Tensor) -> bool:
    """True when no entry is nan or inf.

    A finite sum proves every entry finite (nan and inf propagate through a sum),
    and costs one reduction; only a non-finite sum, which overflow can also
    cause, needs the exact elementwise test.
    """
    if math.isfinite(abs(x.sum().item())):
        return True
    return bool(torch.isfinite(x).all())


def check_outputs_finite(ys: torch.Tensor, t: torch.Tensor, method: str) -> None:
    """SolverError naming the first output time whose state is nan or inf (for backends that do not check)."""
    if all_finite(ys):
        return
    finite = torch.isfinite(ys.reshape(len(t), -1)).all(dim=1)
    first_bad = int((~finite).nonzero()[0])
    reached = float(t.detach()[max(first_bad - 1, 0)])
    raise SolverError(method, reached,
                      f"the state became non-finite (nan or inf) by t={float(t.detach()[first_bad]):.10g}")


def gradient_needed(func, t0: torch.Tensor, y0: torch.Tensor, method: str = "solve") -> bool:
    """Whether a solve must carry a gradient: grad mode is on and ``y0`` needs one, or
    ``func``'s output does (a module's parameters or tensors a closure captured),
    probed with one evaluation (whose output is checked like a first evaluation)."""
    if not torch.is_grad_enabled():
        return False
    if y0.requires_grad:
        return True
    with torch.enable_grad():
        dy = func(t0, y0)
    check_derivative(dy, y0, method)
    return bool(dy.requires_grad)


def refuse_dtypes(method: str, y0: torch.Tensor, refused: tuple, reason: str) -> None:
    """TypeError when ``y0``'s dtype is one ``method`` cannot integrate (``refused``: dtypes, or "complex")."""
    if y0.dtype in refused or ("complex" in refused and y0.is_complex()):
        raise TypeError(f"{method} cannot integrate a {y0.dtype} state ({reason}); use float32 or float64")


def check_func(func) -> None:
    if not callable(func):
        raise TypeError(f"func must be callable as func(t, y) -> dy/dt, got {type(func).__name__}")


def check_y0(y0) -> None:
    if not isinstance(y0, torch.Tensor):
        raise TypeError(f"y0 must be a torch.Tensor, got {type(y0).__name__}")
    if not (y0.is_floating_point() or y0.is_complex()):
        raise TypeError(f"y0 must have a floating-point dtype (float32, float64, ...), got {y0.dtype}")
    if y0.numel() == 0:
        # Backends disagree on an empty state (some return it, others fail inside torch): refused for all.
        raise ValueError(f"y0 has no elements (shape {tuple(y0.shape)}); the initial state needs at least one, "
                         "and a batch at least one row of at least one element")
    if not all_finite(y0):
        raise ValueError("y0 contains nan or inf; the initial state must be finite")


def as_time_tensor(t, y0: torch.Tensor) -> torch.Tensor:
    """``t`` as a tensor; a list or tuple of numbers is accepted and given y0's dtype."""
    if isinstance(t, (list, tuple)):
        if not all(isinstance(v, Real) for v in t):
            raise TypeError("t given as a list or tuple must hold plain numbers")
        return torch.tensor(t, dtype=y0.real.dtype if y0.is_complex() else y0.dtype, device=y0.device)
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"t must be a 1-D torch.Tensor of times, got {type(t).__name__}")
    return t


def check_times(t: torch.Tensor, y0: torch.Tensor) -> list[float]:
    """Checks ``t`` against ``y0`` and returns its values."""
    if t.ndim != 1:
        raise ValueError(f"t must be a 1-D tensor of times, got a {t.ndim}-d tensor of shape {tuple(t.shape)}")
    if len(t) < 2:
        raise ValueError(f"t must hold at least two times (a start and an end), got {len(t)}")
    if not t.is_floating_point():
        raise TypeError(f"t must have a floating-point dtype, got {t.dtype}")
    expected = y0.real.dtype if y0.is_complex() else y0.dtype
    if t.dtype != expected:
        raise TypeError(f"t has dtype {t.dtype} but y0 has {y0.dtype}; convert one, e.g. t.to({expected})")
    if t.device != y0.device:
        raise ValueError(f"t is on {t.device} but y0 is on {y0.device}; put both on the same device")
    times = t.tolist()
    if not all(math.isfinite(v) for v in times):
        raise ValueError("t contains nan or inf; times must be finite")
    gaps = [b - a for a, b in zip(times, times[1:])]
    if not (all(g > 0 for g in gaps) or all(g < 0 for g in gaps)):
        raise ValueError("t must be strictly increasing or strictly decreasing (no repeats, no change of direction)")
    return times


def _positive_number(name: str, value, *, allow_zero: bool) -> None:
    if isinstance(value, torch.Tensor):
        if not bool((value >= 0).all()) or not bool(torch.isfinite(value).all()):
            raise ValueError(f"{name} must be finite and non-negative, got {value}")
        return
    if not isinstance(value, Real) or isinstance(value, bool):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        bound = "non-negative" if allow_zero else "positive"
        raise ValueError(f"{name} must be finite and {bound}, got {value}")


def check_tolerances(info: MethodInfo, rtol, atol) -> None:
    _positive_number("rtol", rtol, allow_zero=True)
    _positive_number("atol", atol, allow_zero=True)
    if info.adaptive and not isinstance(rtol, torch.Tensor) and not isinstance(atol, torch.Tensor):
        if rtol == 0 and atol == 0:
            raise ValueError(f"{info.name} is adaptive: at least one of rtol and atol must be positive")


def check_step_controls(info: MethodInfo, step_size, options: dict) -> None:
    if step_size is not None:
        _positive_number("step_size", step_size, allow_zero=False)
        if info.adaptive:
            raise ValueError(
                f"step_size applies to fixed-step methods; {info.name} is adaptive: control it with rtol/atol"
                + (" or options such as first_step/max_step" if "first_step" in info.options else "")
            )
    for key in ("steps", "max_steps"):
        if key in options:
            value = options[key]
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"options[{key!r}] must be a positive int, got {value!r}")
    if step_size is not None and "steps" in options:
        raise ValueError("give either step_size= (largest step) or options={'steps': n} (steps per interval), not both")


def check_options(info: MethodInfo, options) -> dict:
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise TypeError(f"options must be a dict, got {type(options).__name__}")
    if "step_size" in options and "step_size" not in info.options:
        raise ValueError(_step_size_option_message(info, options["step_size"]))
    unknown = sorted(set(options) - set(info.options))
    if unknown:
        allowed = ", ".join(info.options) if info.options else "none"
        raise ValueError(f"{info.name} does not take options {unknown}; it accepts: {allowed}")
    return dict(options)


def _step_size_option_message(info: MethodInfo, value) -> str:
    """options={"step_size": h} is torchdiffeq's spelling, which node_rl.odeint keeps; solve takes a keyword."""
    odeint = "node_rl.odeint accepts torchdiffeq's options={'step_size': ...} as is"
    if info.adaptive:
        controls = "rtol/atol" + (" or options such as first_step/max_step" if "first_step" in info.options else "")
        return (f"{info.name} does not take options ['step_size']: it is adaptive and takes no step size (control it "
                f"with {controls}); for fixed-step methods node_rl.solve takes step_size= as a keyword, and {odeint}")
    return (f"{info.name} does not take options ['step_size']: node_rl.solve takes the step as a keyword, "
            f"solve(func, y0, t, {info.name!r}, step_size={value!r}); {odeint}")


def check_adjoint(info: MethodInfo, adjoint, func, adjoint_params) -> Optional[tuple]:
    """Checks the adjoint request; returns the parameters to differentiate for backsolve."""
    if adjoint not in ADJOINT_MODES:
        raise ValueError(f"adjoint must be one of {list(ADJOINT_MODES)}, got {adjoint!r}")
    if adjoint not in info.adjoint_modes:
        raise ValueError(f"{info.name} does not support adjoint={adjoint!r}; it supports {list(info.adjoint_modes)}")
    if isinstance(adjoint_params, torch.Tensor):
        # tuple(W) would iterate W's rows, which func never uses: a silent zero gradient.
        raise TypeError("adjoint_params must be a tuple or list of tensors; wrap a single tensor as (W,)")
    if adjoint_params is not None:
        adjoint_params = tuple(adjoint_params)
        if not all(isinstance(p, torch.Tensor) for p in adjoint_params):
            raise TypeError("adjoint_params must be an iterable of tensors")
    if adjoint != "backsolve":
        return adjoint_params
    if adjoint_params is None:
        if not isinstance(func, torch.nn.Module):
            raise ValueError(
                "adjoint='backsolve' needs to know the parameters to differentiate: make func an nn.Module, "
                "or pass adjoint_params=(tensors...) (adjoint_params=() if there are none)"
            )
        adjoint_params = tuple(func.parameters())
    return tuple(p for p in adjoint_params if p.requires_grad)


def check_time_gradient(info: MethodInfo, adjoint, t: torch.Tensor) -> None:
    """Refuses a ``t`` that wants a gradient where none would reach it."""
    if t.requires_grad and torch.is_grad_enabled() and adjoint not in info.time_gradient_modes:
        supported = [m for m in info.time_gradient_modes]
        where = f"only with adjoint in {supported}" if supported else "in no adjoint mode"
        raise ValueError(f"t requires grad, but {info.name} gives gradients with respect to t {where}; "
                         "pass t.detach() or choose another method")


def check_adjoint_tolerance(config) -> None:
    """An adjoint ODE integrated with error control needs ``atol > 0``.

    Its state starts at zero (the parameter gradients, and the adjoint of any output
    that does not enter the loss), where a purely relative tolerance cannot be met:
    the backward solve would fail with a step-size underflow.
    """
    if float(torch.as_tensor(config.atol).min()) == 0:
        raise ValueError(f"{config.method}: adjoint='backsolve' needs atol > 0 (the adjoint state starts at zero, "
                         "where a purely relative tolerance cannot be met); give a small positive atol")


def check_numeric_options(method: str, options: dict, positive=(), non_negative=()) -> None:
    """Options that must be finite numbers, > 0 (step sizes, factors) or >= 0 (minimum steps)."""
    for key in (*positive, *non_negative):
        if key in options:
            value = options[key]
            number = isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value)
            if not number or not (value > 0 if key in positive else value >= 0):
                kind = "positive" if key in positive else "non-negative"
                raise ValueError(f"{method}: options[{key!r}] must be a {kind} finite number, got {value!r}")


def check_derivative(dy, y: torch.Tensor, method: str) -> None:
    """The first evaluation of ``func`` must return something shaped like the state."""
    if not isinstance(dy, torch.Tensor):
        raise TypeError(f"{method}: func(t, y) must return a tensor, got {type(dy).__name__}")
    if dy.shape != y.shape:
        raise ValueError(
            f"{method}: func(t, y) returned shape {tuple(dy.shape)}, "
            f"but dy/dt must have the shape of y, {tuple(y.shape)}"
        )
    if dy.dtype != y.dtype:
        raise TypeError(f"{method}: func(t, y) returned dtype {dy.dtype}, but y has dtype {y.dtype}")
