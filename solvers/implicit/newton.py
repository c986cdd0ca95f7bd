"""Simplified Newton iterations for the stage equations of implicit Runge-Kutta methods.

For a batch of independent rows, each with its own ``t`` and ``h``, solve

    G(Z) = Z - h (A (x) I) F(y + Z) = 0,      F_j = f(t + c_j h, y + Z_j)

with the iteration matrix ``M = I - h (A (x) J)`` held fixed (``J = df/dy`` at the
step's start, reused across steps while Newton converges). Convergence is judged
per row from the contraction rate of successive corrections, as in Hairer &
Wanner's RADAU5: stop early when the remaining error, extrapolated from the
rate, is below ``tol``; give up when the iteration diverges or cannot get there
within ``max_iterations``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..row_arithmetic import divide, power
from .row_ops import FloatOps, NumpyOps, TorchOps, error_scale, rms  # noqa: F401  (error_scale, rms: the kernels' import)

MAX_ITERATIONS = 6


def effective_rtol(rtol: float, dtype: torch.dtype) -> float:
    """``rtol``, but at least ``100 eps`` of the dtype (as scipy does): below that, the
    error and Newton tests would ask for more than the arithmetic can give."""
    return max(rtol, 100 * torch.finfo(dtype).eps)


def newton_tolerance(rtol: float, dtype: torch.dtype) -> float:
    """How far below the error tolerance the stage equations are solved (RADAU5's choice)."""
    eps = torch.finfo(dtype).eps
    rtol = effective_rtol(rtol, dtype)
    return max(10 * eps / rtol, min(0.03, rtol ** 0.5))


# A correction this far below the tolerance is at the rounding floor: accepted whatever
# its ratio to the previous one (which is noise there), also on the first iteration.
NOISE_FLOOR = 1e-2


def iteration_matrix(a: torch.Tensor, jacobians, h: torch.Tensor) -> torch.Tensor:
    """``I - h [a_ij J_j]``, shape ``(B, sD, sD)``; ``jacobians`` is one ``(B, D, D)`` per stage,
    or a single ``(B, D, D)`` shared by all stages (simplified Newton)."""
    stages = a.shape[0]
    if isinstance(jacobians, torch.Tensor):
        rows, dim, _ = jacobians.shape
        blocks = torch.einsum("ij,bkl->bikjl", a, jacobians)
    else:
        rows, dim, _ = jacobians[0].shape
        blocks = torch.einsum("ij,jbkl->bikjl", a, torch.stack(jacobians))
    matrix = blocks.reshape(rows, stages * dim, stages * dim) * -h.to(blocks.dtype).view(rows, 1, 1)
    return matrix + torch.eye(stages * dim, dtype=matrix.dtype, device=matrix.device)


class StageGrid:
    """The stage times ``t + c_j h`` and the scaled step of one attempt, made once and
    reused by every Newton iteration (and by the gradient step)."""

    def __init__(self, c: torch.Tensor, t: torch.Tensor, h: torch.Tensor, dtype: torch.dtype):
        self.times = [t + float(cj) * h for cj in c.tolist()]
        self.h = h.to(dtype).view(-1, 1, 1)


def residual(field, a, grid: StageGrid, y, z):
    """``G(Z) = Z - h (A (x) I) F``, with ``F_j = f(t + c_j h, y + Z_j)``."""
    stages = y.unsqueeze(1) + z
    f = torch.stack([field(grid.times[j], stages[:, j]) for j in range(z.shape[1])], dim=1)
    return z - grid.h * torch.einsum("ij,bjd->bid", a, f)


@dataclass
class NewtonResult:
    z: torch.Tensor  # (B, s, D) stage increments
    converged: torch.Tensor  # (B,) bool
    iterations: torch.Tensor  # (B,) long, iterations done by each row
    rate: torch.Tensor  # (B,) last contraction rate (nan if fewer than two iterations)
    evaluations: int  # batched evaluations of f
    finite: torch.Tensor  # (B,) False where f returned nan/inf


class NewtonMonitor:
    """Convergence bookkeeping of a simplified Newton iteration, as in RADAU5, per row, over row ops
    (``row_ops.py``): ``FloatOps`` for one row, ``NumpyOps`` or ``TorchOps`` for ``(B,)`` arrays.

    ``observe(k, norm)`` takes the scaled norm of iteration ``k``'s correction and returns which rows
    take it; ``all_done()`` says when every row has finished; ``converged``, ``iterations``, ``rate``
    and ``finite`` are per row, in the ops' form. ``done`` is the rows not to iterate (``not active``)
    and ``nan_rates`` a per-row nan in the norms' dtype.
    """

    def __init__(self, ops, done, nan_rates, tol: float, max_iterations: int = MAX_ITERATIONS):
        self.ops, self.tol, self.max_iterations = ops, tol, max_iterations
        self.done = done
        self.converged, self.finite = ops.like(done, False), ops.like(done, True)
        self.iterations = ops.like(done, 0)
        self.rate = self.last_norm = nan_rates

    def all_done(self) -> bool:
        return self.ops.all(self.done)

    def observe(self, k: int, norm):
        ops, tol = self.ops, self.tol
        finite = ops.isfinite(norm)  # nan or inf anywhere in f shows up in the norm
        live = ops.not_(self.done)
        self.iterations += live
        self.finite &= finite | self.done
        negligible = norm <= NOISE_FLOOR * tol
        if k == 0:
            diverging = ops.not_(finite)
            settled = negligible
        else:
            rate = ops.divide(norm, self.last_norm)
            remaining = ops.divide(ops.power(rate, self.max_iterations - k), 1 - rate) * norm
            diverging = ops.not_(finite) | (ops.not_(negligible) & ((rate >= 1) | (remaining > tol)))
            settled = negligible | (ops.divide(rate, 1 - rate) * norm < tol)
        update = live & ops.not_(diverging)
        if k > 0:
            self.rate = ops.where(update, rate, self.rate)
        finished = update & settled
        self.converged |= finished
        self.done |= (live & diverging) | finished
        self.last_norm = ops.where(update, norm, self.last_norm)
        return update


class OneRowMonitor(NewtonMonitor):
    """``NewtonMonitor`` for one row on Python floats, its ``observe`` written as branches: the host path's faster
    kernel behind the same loop (issue 40's rule: a path that the shared form slows keeps its kernel). The shared
    ``observe`` on ``FloatOps`` evaluates every test and ``where`` of the batch form, some twenty ops calls per
    iteration; this one stops at the first decisive test: 1.8 against 3.0 us for a three-iteration solve, measured
    in-process. Its answers are the shared monitor's (tests/test_stiff_host.py holds them to it on random norms)."""

    def __init__(self, done: bool, tol: float, max_iterations: int = MAX_ITERATIONS):  # NewtonMonitor's, on floats
        self.ops, self.tol, self.max_iterations, self.done = FloatOps, tol, max_iterations, done
        self.converged, self.finite, self.iterations = False, True, 0
        self.rate = self.last_norm = math.nan

    def all_done(self) -> bool:
        return self.done

    def observe(self, k: int, norm: float) -> bool:
        if self.done:
            return False
        tol = self.tol
        self.iterations += 1
        finite = math.isfinite(norm)  # nan or inf anywhere in f shows up in the norm
        self.finite = self.finite and finite
        negligible = norm <= NOISE_FLOOR * tol
        if k == 0:
            diverging, settled = not finite, negligible
        else:
            rate = divide(norm, self.last_norm)
            remaining = divide(power(rate, self.max_iterations - k), 1 - rate) * norm
            diverging = not finite or (not negligible and (rate >= 1 or remaining > tol))
            settled = negligible or divide(rate, 1 - rate) * norm < tol
        if diverging:
            self.done = True
            return False
        if k > 0:
            self.rate = rate
        self.last_norm = norm
        if settled:
            self.converged = self.done = True
        return True


def newton_monitor(active: torch.Tensor, tol: float, dtype: torch.dtype, max_iterations: int = MAX_ITERATIONS):
    """A ``NewtonMonitor`` for the torch kernels: it takes ``(B,)`` norm tensors and answers in tensors (``observe``
    in a bool for one row: see ``masked_update``), its tests run where they are cheapest."""
    return _TensorMonitor(active, tol, dtype, max_iterations)


def masked_update(update, new: torch.Tensor, old: torch.Tensor, row_dim: int = 0) -> torch.Tensor:
    """``new`` in the rows (along ``row_dim``) that ``update`` (from ``observe``) marks, ``old`` elsewhere."""
    if isinstance(update, bool):
        return new if update else old
    shape = [1] * new.ndim
    shape[row_dim] = -1
    return torch.where(update.view(shape), new, old)


class _TensorMonitor:
    """``NewtonMonitor`` seen from a torch kernel. One row runs its tests on Python floats, a CPU batch on
    NumPy views of the norms (sharing memory, no copy), a GPU batch on torch: on the CPU each of the some
    twenty tests per iteration costs torch several times NumPy's dispatch, and a single row's several times
    a float's."""

    def __init__(self, active, tol, dtype, max_iterations):
        self.device, self.dtype = active.device, dtype
        if active.shape[0] == 1:
            self.form = ONE_ROW
            self.monitor = OneRowMonitor(not bool(active[0]), tol, max_iterations)
        elif active.device.type == "cpu":
            self.form = CPU_ROWS
            nan_rates = np.full(active.shape[0], math.nan, dtype=torch.empty(0, dtype=dtype).numpy().dtype)
            self.monitor = NewtonMonitor(NumpyOps, (~active).numpy().copy(), nan_rates, tol, max_iterations)
        else:
            self.form = TORCH_ROWS
            nan_rates = torch.full(active.shape, math.nan, dtype=dtype, device=active.device)
            self.monitor = NewtonMonitor(TorchOps, ~active, nan_rates, tol, max_iterations)

    def all_done(self) -> bool:
        return self.monitor.all_done()

    def observe(self, k: int, norm: torch.Tensor):
        if self.form == ONE_ROW:
            return self.monitor.observe(k, float(norm))
        if self.form == CPU_ROWS:
            with np.errstate(all="ignore"):  # nan and inf rates are part of the tests
                return torch.from_numpy(self.monitor.observe(k, norm.numpy()))
        return self.monitor.observe(k, norm)

    def _tensor(self, value, dtype=None):
        if self.form == ONE_ROW:
            return torch.tensor([value], dtype=dtype, device=self.device)
        return torch.from_numpy(value) if self.form == CPU_ROWS else value

    @property
    def converged(self):
        return self._tensor(self.monitor.converged)

    @property
    def finite(self):
        return self._tensor(self.monitor.finite)

    @property
    def iterations(self):
        return self._tensor(self.monitor.iterations, torch.long)

    @property
    def rate(self):
        return self._tensor(self.monitor.rate, self.dtype)


ONE_ROW, CPU_ROWS, TORCH_ROWS = "one row", "CPU rows", "torch rows"


def solve_stages(field, a, grid: StageGrid, y, z0, lu, scale, tol, active,
                 max_iterations=MAX_ITERATIONS) -> NewtonResult:
    """Newton for the rows in ``active``; ``lu`` is ``torch.linalg.lu_factor`` of ``iteration_matrix``."""
    rows, stages, dim = z0.shape
    z = z0
    monitor = newton_monitor(active, tol, scale.dtype, max_iterations)
    evaluations = 0
    for k in range(max_iterations):
        if monitor.all_done():
            break
        g = residual(field, a, grid, y, z)
        evaluations += stages
        correction = -torch.linalg.lu_solve(*lu, g.reshape(rows, stages * dim, 1)).reshape(rows, stages, dim)
        z = masked_update(monitor.observe(k, rms(correction / scale[:, None, :])), z + correction, z)
    return NewtonResult(z=z, converged=monitor.converged & active, iterations=monitor.iterations, rate=monitor.rate,
                        evaluations=evaluations, finite=monitor.finite)


FULL_NEWTON_ITERATIONS = 25


def full_newton(field, jacobian, a, grid: StageGrid, y, z0, scale, tol, max_iterations=FULL_NEWTON_ITERATIONS):
    """Newton with the exact matrix (Jacobians at the current stage values) at every iteration.

    The fallback of the fixed-step methods when simplified Newton fails even with a
    fresh Jacobian: dearer per iteration, but it converges wherever the stage
    equations are locally well posed. Converged when a correction is below ``tol``.
    """
    rows, stages, dim = z0.shape
    z = z0.clone()
    evaluations = 0
    finite = torch.ones(rows, dtype=torch.bool, device=z.device)
    for k in range(max_iterations):
        stage_states = y.unsqueeze(1) + z
        exact = [jacobian(grid.times[j], stage_states[:, j]) for j in range(stages)]
        lu, pivots, info = torch.linalg.lu_factor_ex(iteration_matrix(a, exact, grid.h.view(-1)))
        g = residual(field, a, grid, y, z)
        evaluations += 2 * stages
        finite = torch.isfinite(g).reshape(rows, -1).all(dim=1)
        if bool((info != 0).any()) or not bool(finite.all()):
            break
        correction = -torch.linalg.lu_solve(lu, pivots, g.reshape(rows, stages * dim, 1)).reshape(rows, stages, dim)
        z = z + correction
        norm = rms(correction / scale[:, None, :])
        if bool((norm <= tol).all()):
            ones = torch.ones(rows, dtype=torch.bool, device=z.device)
            return NewtonResult(z=z, converged=ones, iterations=torch.full_like(norm, k + 1, dtype=torch.long),
                                rate=torch.full_like(norm, math.nan), evaluations=evaluations, finite=ones)
    return NewtonResult(z=z, converged=torch.zeros(rows, dtype=torch.bool, device=z.device),
                        iterations=torch.full((rows,), max_iterations, dtype=torch.long, device=z.device),
                        rate=torch.full((rows,), math.nan, dtype=scale.dtype, device=z.device),
                        evaluations=evaluations, finite=finite)
