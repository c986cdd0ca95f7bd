"""What options each kind of torchdiffeq solver takes, the defaults we add, and their checks.

torchdiffeq takes any ``options`` dict and fails late and obscurely on a bad value (a crawl
to the step budget, an IndexError deep inside), so the backend checks them here before a solve,
and builds the keyword arguments it hands to ``odeint``. The lists and checks follow
torchdiffeq 0.2.5.
"""

from __future__ import annotations

import torch

from ..registry import SolveConfig
from ..validation import check_numeric_options
from .real_torchdiffeq import impl_module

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
# The adjoint modes under which gradients reach t, for each kind: torchdiffeq's scipy wrapper goes through numpy.
TIME_GRADIENT_MODES = {"adaptive": (None, "backsolve"), "fixed": (None, "backsolve"), "scipy": ()}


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
    if issubclass(solver_class, impl_module("solvers").AdaptiveStepsizeODESolver):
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
