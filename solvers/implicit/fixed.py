"""Fixed-step implicit methods (backward Euler, implicit midpoint) with simplified Newton.

The grid is the explicit methods' (``steps``/``step_size``, every output hit
exactly); all rows share it and ``func`` gets a 0-d time. ``rtol``/``atol`` set the
Newton tolerance. The first step starts Newton from the explicit (tangent)
prediction ``Z_j = c_j h f(y)``, later ones from the previous step's increments.
The Jacobian is reused from step to step while simplified Newton converges fast,
refreshed when it converges slowly or fails; if it still fails, full Newton (exact
Jacobians at every iterate) takes over, and only if that fails too, which a fixed
step cannot cure, does the solve raise SolverError.
"""

from __future__ import annotations

import torch

from ..errors import SolverError
from ..explicit.runge_kutta import FIXED_GRID_OPTIONS, budgeted_steps
from .method import IMPLICIT_OPTIONS, ImplicitIntegrator, ImplicitSetup
from .implicit_function_gradients import StepRecord
from .newton import (StageGrid, effective_rtol, error_scale, full_newton, iteration_matrix, newton_tolerance,
                     solve_stages)
from ..registry import SolveConfig
from ..stats import SolveStats
from ..validation import all_finite

FIXED_IMPLICIT_OPTIONS = FIXED_GRID_OPTIONS + tuple(o for o in IMPLICIT_OPTIONS if o not in FIXED_GRID_OPTIONS)


class FixedStepImplicit(ImplicitIntegrator):
    def forward(self, setup: ImplicitSetup, t: torch.Tensor, config: SolveConfig, record: bool):
        field, coefficients = setup.field, setup.coefficients
        a, c, d = coefficients.a, coefficients.c, coefficients.d
        y = setup.rows.detach()
        rows = y.shape[0]
        times = t.tolist()
        tol = newton_tolerance(config.rtol, y.dtype)
        rtol = effective_rtol(config.rtol, y.dtype)
        z = None
        jacobian, fresh, lu, lu_h = None, False, None, None
        outputs, records, nfe = [y], [], 0
        for i, n in enumerate(budgeted_steps(times, config)):
            h = (times[i + 1] - times[i]) / n
            h_rows = torch.full((rows,), h, dtype=torch.float64, device=y.device)
            for step in range(n):
                t_step = torch.full((rows,), times[i] + step * h, dtype=torch.float64, device=y.device)
                scale = error_scale(config.atol, rtol, y.abs())
                grid = StageGrid(c, t_step, h_rows, y.dtype)
                if z is None:
                    z = (h * c.to(y.dtype))[None, :, None] * field(t_step, y)[:, None, :]
                    nfe += 1
                while True:
                    if jacobian is None:
                        jacobian, fresh, lu = setup.jacobian(t_step, y), True, None
                        nfe += 1
                    if lu is None or lu_h != h:
                        lu = _factor(iteration_matrix(a, jacobian, h_rows), config.method, t_step[0])
                        lu_h = h
                    result = solve_stages(field, a, grid, y, z, lu, scale, tol,
                                          torch.ones(rows, dtype=torch.bool, device=y.device))
                    nfe += result.evaluations
                    if bool(result.converged.all()):
                        break
                    if fresh:
                        result = full_newton(field, setup.jacobian, a, grid, y, z, scale, tol)
                        nfe += result.evaluations
                        if bool(result.converged.all()):
                            jacobian = None
                            break
                        finite = bool(result.finite.all())
                        cause = ("Newton's method did not converge, simplified or full" if finite
                                 else "the stage values became non-finite")
                        raise SolverError(config.method, float(t_step[0]),
                                          f"{cause} at the fixed step h={h:.4g}; use more steps or an adaptive "
                                          "implicit method", finite=finite)
                    jacobian = None
                z = result.z
                # Slow contraction means the Jacobian has drifted: refresh it for the next step.
                if bool(((result.iterations > 2) & (result.rate > 1e-3)).any()):
                    jacobian = None
                fresh = False
                y_next = y + torch.einsum("j,bjd->bd", d, z)
                if record:
                    reached = i + 1 if step == n - 1 else -1
                    records.append(StepRecord(t=t_step, h=h_rows, y=y, z=z,
                                              output=torch.full((rows,), reached, dtype=torch.long, device=y.device)))
                y = y_next
            if not all_finite(y):
                raise SolverError(config.method, times[i],
                                  f"the state became non-finite (nan or inf) by t={times[i + 1]:.10g}")
            outputs.append(y)
        steps = sum(budgeted_steps(times, config))
        return torch.stack(outputs), records, SolveStats(nfe=nfe, steps=steps, rejected=0)


def _factor(matrix, method, t):
    lu, pivots, info = torch.linalg.lu_factor_ex(matrix)
    if bool((info != 0).any()):
        raise SolverError(method, float(t), "the Newton iteration matrix I - h A (x) J is singular")
    return lu, pivots
