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


def error_scale(atol, rtol, magnitude: torch.Tensor) -> torch.Tensor:
    """``atol + rtol |y|``, kept positive so that a zero component with ``atol=0`` divides as 0."""
    return (atol + rtol * magnitude).clamp_min(torch.finfo(magnitude.dtype).tiny)


def rms(x: torch.Tensor) -> torch.Tensor:
    """Root-mean-square over every dimension but the first (the row)."""
    flat = x.reshape(x.shape[0], -1)
    return torch.linalg.vector_norm(flat, dim=1) / math.sqrt(flat.shape[1])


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


def newton_monitor(active: torch.Tensor, tol: float, dtype: torch.dtype, max_iterations: int = MAX_ITERATIONS):
    """Convergence bookkeeping of a simplified Newton iteration, as in RADAU5, per row.

    ``observe(k, norm)`` takes the scaled norm of iteration ``k``'s correction and
    returns which rows take it (a ``(B,)`` bool tensor, or a bool for one row: see
    ``masked_update``); ``all_done()`` says when every row has finished; ``converged``,
    ``iterations``, ``rate`` and ``finite`` are ``(B,)`` tensors.
    """
    if active.shape[0] == 1:
        return _OneRowMonitor(active, tol, dtype, max_iterations)
    return _RowsMonitor(active, tol, dtype, max_iterations)


def masked_update(update, new: torch.Tensor, old: torch.Tensor, row_dim: int = 0) -> torch.Tensor:
    """``new`` in the rows (along ``row_dim``) that ``update`` (from ``observe``) marks, ``old`` elsewhere."""
    if isinstance(update, bool):
        return new if update else old
    shape = [1] * new.ndim
    shape[row_dim] = -1
    return torch.where(update.view(shape), new, old)


class _RowsMonitor:
    """The tests per row of a batch. On the CPU they run on NumPy views of the norms: some twenty
    ops on ``(B,)`` arrays per iteration, which torch dispatches at several times NumPy's cost; the
    rows' answers come back as torch tensors (sharing memory, no copy)."""

    def __init__(self, active, tol, dtype, max_iterations):
        rows = active.shape[0]
        self.tol, self.max_iterations = tol, max_iterations
        self.on_host = active.device.type == "cpu"
        self.where, self.isfinite = (np.where, np.isfinite) if self.on_host else (torch.where, torch.isfinite)
        self.to_tensor = torch.from_numpy if self.on_host else (lambda x: x)
        done = ~active
        self.done = done.numpy().copy() if self.on_host else done
        like = self.done
        nan = float("nan")
        if self.on_host:
            self._converged, self._finite = np.zeros_like(like), np.ones_like(like)
            self._iterations = np.zeros(rows, dtype=np.int64)
            self._rate = np.full(rows, nan, dtype=torch.empty(0, dtype=dtype).numpy().dtype)
        else:
            self._converged, self._finite = torch.zeros_like(like), torch.ones_like(like)
            self._iterations = torch.zeros(rows, dtype=torch.long, device=active.device)
            self._rate = torch.full((rows,), nan, dtype=dtype, device=active.device)
        self.last_norm = self._rate.copy() if self.on_host else self._rate.clone()

    def all_done(self) -> bool:
        return bool(self.done.all())

    def observe(self, k: int, norm: torch.Tensor) -> torch.Tensor:
        if self.on_host:
            with np.errstate(all="ignore"):  # nan and inf rates are part of the tests
                return self.to_tensor(self._observe(k, norm.numpy()))
        return self._observe(k, norm)

    def _observe(self, k, norm):
        tol = self.tol
        finite = self.isfinite(norm)  # nan or inf anywhere in f shows up in the norm
        live = ~self.done
        self._iterations += live
        self._finite &= finite | self.done
        negligible = norm <= NOISE_FLOOR * tol
        if k == 0:
            diverging = ~finite
            settled = negligible
        else:
            new_rate = norm / self.last_norm
            remaining = new_rate ** (self.max_iterations - k) / (1 - new_rate) * norm
            diverging = ~finite | (~negligible & ((new_rate >= 1) | (remaining > tol)))
            settled = negligible | (new_rate / (1 - new_rate) * norm < tol)
        update = live & ~diverging
        if k > 0:
            self._rate = self.where(update, new_rate, self._rate)
        finished = update & settled
        self._converged |= finished
        self.done |= (live & diverging) | finished
        self.last_norm = self.where(update, norm, self.last_norm)
        return update

    @property
    def converged(self):
        return self.to_tensor(self._converged)

    @property
    def finite(self):
        return self.to_tensor(self._finite)

    @property
    def iterations(self):
        return self.to_tensor(self._iterations)

    @property
    def rate(self):
        return self.to_tensor(self._rate)


class ScalarMonitor:
    """The same tests for a single row, in Python floats: on a small problem each tensor op
    costs microseconds and the bookkeeping would cost as much as the iteration itself.

    ``observe(k, norm)`` takes a float and returns a bool; ``done``, ``converged``, ``finite``,
    ``iterations`` and ``rate`` are plain Python values (the host path reads them as they are).
    """

    def __init__(self, active: bool, tol: float, max_iterations: int = MAX_ITERATIONS):
        self.tol, self.max_iterations = tol, max_iterations
        self.done = not active
        self.converged, self.finite, self.iterations = False, True, 0
        self.rate = self.last_norm = math.nan

    def all_done(self) -> bool:
        return self.done

    def observe(self, k: int, value: float) -> bool:
        if self.done:
            return False
        tol = self.tol
        finite = math.isfinite(value)
        self.iterations += 1
        self.finite &= finite
        negligible = value <= NOISE_FLOOR * tol
        if not finite:
            self.done = True
            return False
        if k == 0:
            settled = negligible
        else:
            rate = value / self.last_norm if self.last_norm > 0 else math.inf
            if not negligible and (rate >= 1 or rate ** (self.max_iterations - k) / (1 - rate) * value > tol):
                self.done = True
                return False
            self.rate = rate
            settled = negligible or (rate < 1 and rate / (1 - rate) * value < tol)
        self.last_norm = value
        if settled:
            self.converged = self.done = True
        return True


class _OneRowMonitor:
    """``ScalarMonitor``'s answers as the ``(1,)`` tensors that the batched loop reads."""

    def __init__(self, active, tol, dtype, max_iterations):
        self.like = dict(device=active.device)
        self.dtype = dtype
        self.scalar = ScalarMonitor(bool(active[0]), tol, max_iterations)

    def all_done(self) -> bool:
        return self.scalar.done

    def observe(self, k: int, norm: torch.Tensor) -> bool:
        return self.scalar.observe(k, float(norm))

    @property
    def converged(self):
        return torch.tensor([self.scalar.converged], **self.like)

    @property
    def finite(self):
        return torch.tensor([self.scalar.finite], **self.like)

    @property
    def iterations(self):
        return torch.tensor([self.scalar.iterations], dtype=torch.long, **self.like)

    @property
    def rate(self):
        return torch.tensor([self.scalar.rate], dtype=self.dtype, **self.like)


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
