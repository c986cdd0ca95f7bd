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

from dataclasses import dataclass

import torch

MAX_ITERATIONS = 6


def newton_tolerance(rtol: float, dtype: torch.dtype) -> float:
    """How far below the error tolerance the stage equations are solved (RADAU5's choice)."""
    eps = torch.finfo(dtype).eps
    return max(10 * eps / max(rtol, 1e-300), min(0.03, rtol ** 0.5))


def rms(x: torch.Tensor) -> torch.Tensor:
    """Root-mean-square over every dimension but the first (the row)."""
    return x.reshape(x.shape[0], -1).pow(2).mean(dim=1).sqrt()


def iteration_matrix(a: torch.Tensor, jacobians, h: torch.Tensor) -> torch.Tensor:
    """``I - h [a_ij J_j]``, shape ``(B, sD, sD)``; ``jacobians`` is one ``(B, D, D)`` per stage
    (the same tensor for all stages in simplified Newton)."""
    stages = a.shape[0]
    rows, dim, _ = jacobians[0].shape
    blocks = torch.stack([torch.stack([a[i, j] * jacobians[j] for j in range(stages)], dim=1)
                          for i in range(stages)], dim=1)  # (B, s, s, D, D)
    matrix = -h.to(blocks.dtype).view(rows, 1, 1, 1, 1) * blocks
    matrix = matrix.permute(0, 1, 3, 2, 4).reshape(rows, stages * dim, stages * dim)
    return matrix + torch.eye(stages * dim, dtype=matrix.dtype, device=matrix.device)


def stage_values(field, a, c, t, y, h, z):
    """``F_j = f(t + c_j h, y + Z_j)`` for every stage, shape ``(B, s, D)``."""
    return torch.stack([field(t + c[j] * h, y + z[:, j]) for j in range(a.shape[0])], dim=1)


def residual(field, a, c, t, y, h, z):
    """``G(Z) = Z - h (A (x) I) F``."""
    f = stage_values(field, a, c, t, y, h, z)
    return z - h.to(z.dtype).view(-1, 1, 1) * torch.einsum("ij,bjd->bid", a, f)


@dataclass
class NewtonResult:
    z: torch.Tensor  # (B, s, D) stage increments
    converged: torch.Tensor  # (B,) bool
    iterations: torch.Tensor  # (B,) long, iterations done by each row
    rate: torch.Tensor  # (B,) last contraction rate (nan if fewer than two iterations)
    evaluations: int  # batched evaluations of f
    finite: torch.Tensor  # (B,) False where f returned nan/inf


def solve_stages(field, a, c, t, y, h, z0, lu, scale, tol, active, max_iterations=MAX_ITERATIONS) -> NewtonResult:
    """Newton for the rows in ``active``; ``lu`` is ``torch.linalg.lu_factor`` of ``iteration_matrix``."""
    rows, stages, dim = z0.shape
    z = z0.clone()
    done = ~active
    converged = torch.zeros_like(active)
    finite_rows = torch.ones_like(active)
    iterations = torch.zeros(rows, dtype=torch.long, device=z.device)
    rate = torch.full((rows,), float("nan"), dtype=scale.dtype, device=z.device)
    last_norm = torch.full((rows,), float("nan"), dtype=scale.dtype, device=z.device)
    evaluations = 0
    for k in range(max_iterations):
        if bool(done.all()):
            break
        g = residual(field, a, c, t, y, h, z)
        evaluations += stages
        finite = torch.isfinite(g).reshape(rows, -1).all(dim=1)
        correction = -torch.linalg.lu_solve(*lu, g.reshape(rows, stages * dim, 1)).reshape(rows, stages, dim)
        norm = rms(correction / scale[:, None, :])
        new_rate = norm / last_norm
        if k == 0:
            diverging = ~finite
        else:
            remaining = new_rate ** (max_iterations - k) / (1 - new_rate) * norm
            diverging = ~finite | (new_rate >= 1) | (remaining > tol)
        live = ~done
        iterations += live
        finite_rows &= finite | done
        done = done | (live & diverging)
        update = live & ~diverging
        z = torch.where(update[:, None, None], z + correction, z)
        if k > 0:
            rate = torch.where(update, new_rate, rate)
        settled = (norm == 0) | ((new_rate / (1 - new_rate) * norm < tol) if k > 0 else torch.zeros_like(update))
        converged = converged | (update & settled)
        done = done | (update & settled)
        last_norm = torch.where(update, norm, last_norm)
    return NewtonResult(z=z, converged=converged & active, iterations=iterations, rate=rate,
                        evaluations=evaluations, finite=finite_rows)
