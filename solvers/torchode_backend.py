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

from .errors import SolverError
from .registry import Method, MethodInfo, SolveConfig
from .stats import SolveStats
from .rowwise import RowwiseField, as_rows
from .validation import check_numeric_options

_STEPPERS = {"dopri5": (torchode.Dopri5, 5), "tsit5": (torchode.Tsit5, 5)}
_OPTIONS = ("max_steps", "first_step", "min_step", "max_step", "safety", "factor_min", "factor_max",
            "pcoeff", "icoeff", "dcoeff")
_STATUS = {int(s.value): s.name.lower().replace("_", " ") for s in torchode.Status}
# torchode has no step limit by default; this one (attempted steps per row) ends a stiff
# problem in about a minute, far above what a non-stiff one needs.
DEFAULT_MAX_STEPS = 100_000


def _controller(term, config: SolveConfig):
    options = config.options
    common = dict(term=term, dt_min=options.get("min_step"), dt_max=options.get("max_step"),
                  safety=options.get("safety", 0.9), factor_min=options.get("factor_min", 0.2),
                  factor_max=options.get("factor_max", 10.0))
    if any(key in options for key in ("pcoeff", "icoeff", "dcoeff")):
        return torchode.PIDController(config.atol, config.rtol, options.get("pcoeff", 0.0),
                                      options.get("icoeff", 1.0), options.get("dcoeff", 0.0), **common)
    return torchode.IntegralController(config.atol, config.rtol, **common)


def _make_integrate(stepper_class):
    def integrate(func, y0, t, config: SolveConfig):
        check_numeric_options(config.method, config.options,
                              positive=("first_step", "min_step", "max_step", "safety", "factor_min", "factor_max"),
                              non_negative=("pcoeff", "icoeff", "dcoeff"))
        flat, state_shape, batched = as_rows(y0)
        rows = flat.shape[0]
        term = torchode.ODETerm(RowwiseField(func, state_shape, batched, config.method))
        solver = torchode.AutoDiffAdjoint(stepper_class(term=term), _controller(term, config),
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
        if budget:
            cause += f" (step budget exhausted: {config.options.get('max_steps', DEFAULT_MAX_STEPS)} attempted steps)"
            advice = ("; raise options['max_steps'], or if the problem is stiff, an implicit method (radau5, "
                      "scipy:BDF) needs far fewer steps")
        # torchode does not report the time a failed row reached, only the outputs it filled.
        raise SolverError(config.method, float(t.detach()[max(reached, 0)]),
                          f"torchode reported {cause} for batch row {row} "
                          f"({len(failed)} of {len(status)} rows failed); "
                          f"t is the last output time that row reached{advice}", budget=budget)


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
