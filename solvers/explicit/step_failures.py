"""The adaptive explicit loop's failures, worded once for both its forms (``where``: "" for a shared step, or
which batch row failed)."""

from __future__ import annotations

from ..errors import SolverError

STIFF_HINT = "if the problem is stiff, an implicit method (radau5, kvaerno5, scipy:BDF) needs far fewer steps"


def budget_exhausted(method: str, t0: float, max_num_steps: int, output_time: float, where: str) -> SolverError:
    return SolverError(method, t0, f"step budget exhausted: {max_num_steps} attempted steps{where} toward the output "
                       f"at t={output_time:.10g}; raise options['max_num_steps'], or {STIFF_HINT}", budget=True)


def underflow(method: str, t0: float, dt: float, where: str) -> SolverError:
    return SolverError(method, t0, f"step size underflow{where} (dt={dt:.3g}); {STIFF_HINT}", finite=True)


def non_finite(method: str, t0: float, t1: float, where: str) -> SolverError:
    return SolverError(method, t0, f"the state{where} became non-finite (nan or inf) in the step from t={t0:.10g} "
                       f"to t={t1:.10g}")
