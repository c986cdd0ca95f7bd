"""dopri5, bosh3 and tsit5 behind the registry: the in-house adaptive stepper (``explicit/adaptive_rk``), with
torchdiffeq's options and defaults, and torchdiffeq itself for the requests the stepper does not serve.

``explicit/served`` decides what the stepper serves (for ``node_rl.odeint`` too): a real float32 or float64
state, times without a gradient, number tolerances, and the options ``norm``, ``first_step``, ``min_step``,
``max_step``, ``safety``, ``ifactor``, ``dfactor``, ``max_num_steps`` (attempted steps per output interval,
default 100000 as for the torchdiffeq methods) and ``per_row``. dopri5 and bosh3 hand the rest to
``torchdiffeq:dopri5`` / ``torchdiffeq:bosh3`` unchanged: ``step_t``, ``jump_t``, a time ``dtype`` other than
float64, tensor tolerances, a complex state and gradients with respect to ``t``. tsit5 has no torchdiffeq
counterpart and refuses what it cannot do. Half precision is refused by all three (``check``).
``adjoint="backsolve"`` is the in-house adjoint (``explicit/adaptive_adjoint``), with torchdiffeq's default
adjoint norm."""

from __future__ import annotations

from dataclasses import replace

import torch

from . import registry
from .backends import torchdiffeq_options
from .backends.torchdiffeq_options import _ADAPTIVE_OPTIONS, TIME_GRADIENT_MODES, _check_options, _checked_norm
from .registry import Method, MethodInfo, SolveConfig
from .validation import check_adjoint_tolerance, refuse_dtypes
from .explicit.adaptive_adjoint import AdjointSolve, adjoint_norm
from .explicit.adaptive_adjoint import backsolve as adaptive_backsolve
from .explicit.adaptive_rk import AdaptiveRK
from .explicit.served import served
from .explicit.embedded_tableaux import BOSH3, DOPRI5, TSIT5
from .explicit.step_control import StepControl

# The budget the torchdiffeq methods have (torchdiffeq_options explains the figure).
DEFAULT_MAX_NUM_STEPS = torchdiffeq_options.DEFAULT_MAX_NUM_STEPS
IN_HOUSE_OPTIONS = ("norm", "min_step", "max_step", "first_step", "safety", "ifactor", "dfactor", "max_num_steps",
                    "per_row")
_STEPPED_AS_GIVEN = ("first_step", "min_step", "max_step", "safety", "ifactor", "dfactor", "max_num_steps")

PAIRS = {"dopri5": (DOPRI5, "Dormand-Prince 5(4), torchdiffeq's rules and steps, run in-house"),
         "bosh3": (BOSH3, "Bogacki-Shampine 3(2), torchdiffeq's rules and steps, run in-house"),
         "tsit5": (TSIT5, "Tsitouras 5(4), with torchdiffeq's step-size rules, run in-house")}
# Each pair's torchdiffeq counterpart, which serves what the stepper does not (torchdiffeq 0.2.5 has no tsit5).
# Named here rather than looked up, so that registering the pairs does not import torchdiffeq; a test holds
# the names to torchdiffeq's solvers.
TORCHDIFFEQ_COUNTERPARTS = {"dopri5": "torchdiffeq:dopri5", "bosh3": "torchdiffeq:bosh3", "tsit5": None}


def control_of(config: SolveConfig) -> StepControl:
    """The controller for a checked request: its tolerances and options, the step budget defaulted."""
    options = config.options
    settings = {key: options[key] for key in _STEPPED_AS_GIVEN if key in options}  # not per_row: the loop's choice
    settings.setdefault("max_num_steps", DEFAULT_MAX_NUM_STEPS)
    norm = _checked_norm(options["norm"], config.method) if "norm" in options else None
    return StepControl(rtol=float(config.rtol), atol=float(config.atol), norm=norm, **settings)


def for_torchdiffeq(config: SolveConfig) -> SolveConfig:
    """The request as torchdiffeq's method takes it: ``per_row`` is in-house only."""
    if config.options.get("per_row"):
        raise ValueError(f"{config.method}: options['per_row'] is served by the in-house stepper only, which does not "
                         "serve step_t, jump_t, a time dtype, tensor tolerances, a complex state or gradients "
                         "through t")
    return replace(config, options={k: v for k, v in config.options.items() if k != "per_row"})


def _check_per_row(y0: torch.Tensor, config: SolveConfig) -> None:
    options = config.options
    if "per_row" not in options:
        return
    if not isinstance(options["per_row"], bool):
        raise TypeError(f"{config.method}: options['per_row'] must be True or False, got {options['per_row']!r}")
    if options["per_row"] and y0.dim() == 0:
        raise ValueError(f"{config.method}: options['per_row'] steps each row of y0 (its first dimension) on its own; "
                         "y0 is 0-d")
    if options["per_row"] and "norm" in options:
        raise ValueError(f"{config.method}: options['per_row'] measures each row with the RMS norm; it takes no "
                         "options['norm']")


def in_house_method(name: str) -> Method:
    """The registry Method of one pair; its torchdiffeq counterpart (looked up when first needed, which imports
    torchdiffeq) serves what the stepper does not."""
    pair, description = PAIRS[name]
    stepper = AdaptiveRK(pair)
    fallback_name = TORCHDIFFEQ_COUNTERPARTS[name]
    has_fallback = fallback_name is not None

    def fallback() -> Method:
        return registry.get(fallback_name)

    def check(y0, config):
        _check_per_row(y0, config)
        _check_options(config)
        refuse_dtypes(config.method, y0, (torch.float16, torch.bfloat16),
                      "its step-size control underflows in float16 and crawls in bfloat16, whose values cannot "
                      "meet its tolerances")
        if not has_fallback:
            refuse_dtypes(config.method, y0, ("complex",), "the in-house stepper has no complex arithmetic")

    def or_torchdiffeq(in_house, torchdiffeq_call):
        """``in_house`` for a checked call the stepper serves (``explicit/served`` decides), else the counterpart."""
        def call(func, y0, t, config, *rest):
            check(y0, config)
            if has_fallback and not served(y0, t, config.rtol, config.atol, config.options, own_options=("per_row",)):
                return torchdiffeq_call(fallback(), func, y0, t, for_torchdiffeq(config), *rest)
            return in_house(func, y0, t, config, *rest)
        return call

    def solved(func, y0, t, config, keep_outputs):
        return stepper.solve(func, y0, t.tolist(), control_of(config), keep_outputs=keep_outputs,
                             method=config.method, per_row=bool(config.options.get("per_row")))

    def integrate(func, y0, t, config):
        outputs, stats = solved(func, y0, t, config, keep_outputs=True)
        return torch.stack(outputs), stats

    def final(func, y0, t, config):
        outputs, stats = solved(func, y0, t, config, keep_outputs=False)
        return outputs[-1], stats

    def final_of_torchdiffeq(method, func, y0, t, config):
        ys, stats = method.integrate(func, y0, t, config)
        return ys[-1], stats

    def backsolve(func, y0, t, config, params):
        if config.options.get("per_row"):
            raise ValueError(f"{config.method}: options['per_row'] works with adjoint=None and adjoint='checkpoint', "
                             "not with 'backsolve' (whose backward pass is one solve of the whole batch)")
        check_adjoint_tolerance(config)
        control = control_of(config)
        norm = adjoint_norm(control.norm, y0.shape, params, None)
        solve = AdjointSolve(stepper, control, stepper, replace(control, norm=norm), config.method)
        return adaptive_backsolve(solve, func, y0, t.tolist(), params)

    info = MethodInfo(
        name=name, backend="node_rl", order=pair.tableau.order, adaptive=True,
        options=_ADAPTIVE_OPTIONS + ("per_row",) if has_fallback else IN_HOUSE_OPTIONS,
        time_gradient_modes=TIME_GRADIENT_MODES["adaptive"] if has_fallback else (),
        description=description, budget=("max_num_steps", DEFAULT_MAX_NUM_STEPS))
    return Method(info=info, integrate=or_torchdiffeq(integrate, lambda method, *call: method.integrate(*call)),
                  final=or_torchdiffeq(final, final_of_torchdiffeq),
                  backsolve=or_torchdiffeq(backsolve, lambda method, *call: method.backsolve(*call)))
