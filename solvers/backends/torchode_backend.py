"""torchode's solvers behind the registry: every batch row steps on its own.

torchode integrates a batch of independent problems, each row with its own step
size and error control, so one hard sample does not slow the others down. The
state is ``(B, D)`` (or any ``(B, ...)``, flattened per row), or ``(D,)`` for a
single problem. Because rows sit at different times, ``func`` receives ``t`` as
a tensor of shape ``(B, 1, ...)`` that broadcasts against ``y`` row by row (a
0-d tensor for an unbatched ``y0``).
"""

from __future__ import annotations

import torch
import torchode

from ..errors import SolverError
from ..registry import Method, MethodInfo, SolveConfig
from ..stats import SolveStats
from ..rowwise import RowwiseField, as_rows
from ..validation import check_numeric_options, refuse_dtypes

_STEPPERS = {"dopri5": (torchode.Dopri5, 5), "tsit5": (torchode.Tsit5, 5)}
_OPTIONS = ("max_steps", "first_step", "min_step", "max_step", "safety", "factor_min", "factor_max",
            "pcoeff", "icoeff", "dcoeff")
_STATUS = {int(s.value): s.name.lower().replace("_", " ") for s in torchode.Status}
# torchode has no step limit by default; this one (attempted steps per row) ends a stiff
# problem in about a minute, far above what a non-stiff one needs.
DEFAULT_MAX_STEPS = 100_000


def _guarded(controller_class):
    """``controller_class`` with a step-size underflow check of our own.

    torchode has none: a step that can no longer meet the tolerances shrinks below the
    resolution of ``t`` (``t + dt == t``) and the row makes no progress until the step
    budget runs out, a minute later. Its ``dt_min`` cannot stand in: it also flags rows
    that have finished (their step is clamped to 0) and so stops a batch whose rows end
    at different times. Here a row is stopped (REACHED_DT_MIN) when it has not reached
    its end and its next step is below ``options['min_step']`` or four units in the
    last place of its time.
    """

    class Guarded(controller_class):
        def __init__(self, *args, t_end: torch.Tensor, min_step, **kwargs):
            super().__init__(*args, **kwargs)
            self.t_end, self.min_step = t_end, min_step

        def adapt_step_size(self, t0, dt, y0, step_result, state, stats):
            accept, dt_next, state, status = super().adapt_step_size(t0, dt, y0, step_result, state, stats)
            t_new = torch.where(accept, t0 + dt, t0)
            resolution = 4 * torch.finfo(t0.dtype).eps * torch.maximum(t0.abs(), t_new.abs())
            floor = resolution if self.min_step is None else resolution.clamp(min=self.min_step)
            unfinished = (self.t_end - t_new).abs() > resolution
            underflow = unfinished & (dt_next.abs() < floor)
            if status is None:
                status = torch.zeros_like(underflow, dtype=torch.long)
            status = torch.where(underflow, torchode.Status.REACHED_DT_MIN.value, status)
            return accept, dt_next, state, status

    return Guarded


_INTEGRAL, _PID = _guarded(torchode.IntegralController), _guarded(torchode.PIDController)


def _controller(term, config: SolveConfig, t: torch.Tensor, rows: int):
    options = config.options
    common = dict(term=term, dt_max=options.get("max_step"), safety=options.get("safety", 0.9),
                  factor_min=options.get("factor_min", 0.2), factor_max=options.get("factor_max", 10.0),
                  t_end=t.detach()[-1].expand(rows), min_step=options.get("min_step"))
    if any(key in options for key in ("pcoeff", "icoeff", "dcoeff")):
        return _PID(config.atol, config.rtol, options.get("pcoeff", 0.0), options.get("icoeff", 1.0),
                    options.get("dcoeff", 0.0), **common)
    return _INTEGRAL(config.atol, config.rtol, **common)


def _make_integrate(stepper_class):
    def integrate(func, y0, t, config: SolveConfig):
        check_numeric_options(config.method, config.options,
                              positive=("first_step", "min_step", "max_step", "safety", "factor_min", "factor_max"),
                              non_negative=("pcoeff", "icoeff", "dcoeff"))
        _check_factors(config)
        refuse_dtypes(config.method, y0, ("complex",), "torchode's step-size controller has no complex support")
        largest = torch.finfo(y0.dtype).max
        for name, tolerance in (("rtol", config.rtol), ("atol", config.atol)):
            if float(torch.as_tensor(tolerance).max()) > largest:  # torchode converts it to the state's dtype
                raise ValueError(f"{config.method}: {name}={tolerance} is beyond the range of the state's dtype "
                                 f"{y0.dtype} (at most {largest:.4g})")
        flat, state_shape, batched = as_rows(y0)
        rows = flat.shape[0]
        term = torchode.ODETerm(RowwiseField(func, state_shape, batched, config.method))
        solver = torchode.AutoDiffAdjoint(stepper_class(term=term), _controller(term, config, t, rows),
                                          max_steps=config.options.get("max_steps", DEFAULT_MAX_STEPS))
        problem = torchode.InitialValueProblem(y0=flat, t_eval=t.expand(rows, -1))
        dt0 = config.options.get("first_step")
        if dt0 is not None:
            direction = 1.0 if float(t.detach()[-1]) > float(t.detach()[0]) else -1.0
            dt0 = torch.full((rows,), direction * dt0, dtype=t.dtype, device=t.device)
        solution = solver.solve(problem, term=term, dt0=dt0)
        _raise_on_failure(solution, t, config)
        ys = solution.ys.transpose(0, 1).reshape(len(t), *y0.shape)
        accepted = solution.stats["n_accepted"].cpu()
        attempted = solution.stats["n_steps"].cpu()
        nfe = solution.stats["n_f_evals"].cpu()
        if not batched:
            accepted, attempted, nfe = accepted[0], attempted[0], nfe[0]
        return ys, SolveStats(nfe=nfe, steps=accepted, rejected=attempted - accepted)

    return integrate


def _check_factors(config: SolveConfig) -> None:
    """Factors with which rejected steps would never (or ever less) shrink retry until the budget runs out."""
    options = config.options
    limits = {"safety": (lambda v: v < 1, "below 1"), "factor_min": (lambda v: v < 1, "below 1"),
              "factor_max": (lambda v: v > 1, "above 1")}
    for key, (within, allowed) in limits.items():
        if key in options and not within(options[key]):
            raise ValueError(f"{config.method}: options[{key!r}] must be {allowed}, got {options[key]!r}")


def _raise_on_failure(solution, t: torch.Tensor, config: SolveConfig) -> None:
    status = solution.status.cpu()
    failed = (status != 0).nonzero().flatten()
    if len(failed):
        row = int(failed[0])
        reached = int(solution.stats["n_initialized"][row]) - 1
        code = int(status[row])
        cause = _STATUS.get(code, f"status {code}")
        advice = ""
        budget = code == int(torchode.Status.REACHED_MAX_STEPS.value)
        underflow = code == int(torchode.Status.REACHED_DT_MIN.value)
        if underflow:
            floor = (f"options['min_step'] = {config.options['min_step']:.3g}" if "min_step" in config.options
                     else "four units in the last place of the time")
            cause = f"step size underflow (the step fell below {floor})"
        if budget:
            cause += f" (step budget exhausted: {config.options.get('max_steps', DEFAULT_MAX_STEPS)} attempted steps)"
            advice = ("; raise options['max_steps'], or if the problem is stiff, an implicit method (radau5, "
                      "scipy:BDF) needs far fewer steps")
        # torchode does not report the time a failed row reached, only the outputs it filled.
        raise SolverError(config.method, float(t.detach()[max(reached, 0)]),
                          f"torchode reported {cause} for batch row {row} "
                          f"({len(failed)} of {len(status)} rows failed); "
                          f"t is the last output time that row reached{advice}", budget=budget, finite=underflow)


def methods() -> list[Method]:
    out = []
    for name, (stepper_class, order) in _STEPPERS.items():
        info = MethodInfo(
            name=f"torchode:{name}", backend="torchode", order=order, adaptive=True, per_sample=True,
            options=_OPTIONS, time_gradient_modes=(None,), budget=("max_steps", DEFAULT_MAX_STEPS),
            description=f"torchode's {name}: each batch row with its own adaptive step size",
        )
        out.append(Method(info=info, integrate=_make_integrate(stepper_class)))
    return out
