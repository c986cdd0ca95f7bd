"""Adaptive Radau IIA of order 5 for stiff problems, every batch row with its own step.

The method of Hairer & Wanner's RADAU5 (Solving ODEs II, IV.8), vectorised over a
batch of independent rows (the loop, controller and output landing are in
``adaptive.py``). Per attempt and row:

- the stage equations are solved by simplified Newton, starting from the previous
  step's collocation polynomial extrapolated forward. As in RADAU5, the
  ``3D x 3D`` Newton system is not formed: with ``A^-1 = T Lambda T^-1``
  (one real eigenvalue gamma, one complex pair alpha +- i beta) and ``W = T^-1 Z``,
  it splits into one real ``D x D`` system with ``gamma I - h J`` and one complex
  one with ``(alpha - i beta) I - h J``. Both are factored once per change of
  ``h`` or of the Jacobian, not once per attempt. (Written with ``h`` on ``J``
  rather than ``1/h`` on ``gamma``, nothing in them overflows before ``f`` does);
- the embedded error estimate ``(gamma I - h J)^-1 (h f + sum e_i Z_i)`` (refined
  once after a rejection) reuses the real factorization.

Meant for states of up to a few hundred components per row.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .adaptive import DEFAULT_MAX_STEPS, AdaptiveImplicitRun, StageSolution
from .method import IMPLICIT_OPTIONS, ImplicitIntegrator, ImplicitSetup
from .radau_fused import FUSED_MAX_DIM, FusedNewtonMatrix
from .radau_algebra import ALPHA_MINUS_I_BETA, GAMMA, TRANSFORM, lagrange_coefficients
from .tableaux import RADAU_ERROR_WEIGHTS, RADAU_IIA_5
from .newton import MAX_ITERATIONS, error_scale, newton_monitor, masked_update, rms
from ..registry import SolveConfig
from ..validation import check_numeric_options
from .host import loop as host
from .host.radau import HostRadauRun

RADAU_OPTIONS = IMPLICIT_OPTIONS + ("first_step", "max_step")
__all__ = ["DEFAULT_MAX_STEPS", "RADAU_OPTIONS", "Radau5"]  # radau5's step budget, as the registry states it


class Radau5(ImplicitIntegrator):
    per_row_time = True

    def __init__(self):
        super().__init__(RADAU_IIA_5)

    def forward(self, setup: ImplicitSetup, t: torch.Tensor, config: SolveConfig, record: bool):
        check_numeric_options(config.method, config.options, positive=("first_step", "max_step"))
        if host.serves(setup, config):
            return HostRadauRun(setup, t, config, record).solve()
        return _RadauRun(setup, t, config, record).solve()


class _RadauRun(AdaptiveImplicitRun):
    error_exponent = 0.25  # the error estimate is of order 3

    def __init__(self, setup: ImplicitSetup, t: torch.Tensor, config: SolveConfig, record: bool):
        super().__init__(setup, t, config, record)
        c = setup.coefficients.c
        self.stage_offsets = [float(cj) for cj in c.tolist()]
        self.c64 = c.to(torch.float64)
        like = dict(dtype=self.dtype, device=self.device)
        self.transform = torch.tensor(TRANSFORM, **like)
        self.inverse_transform = torch.tensor(np.linalg.inv(TRANSFORM), **like)
        self.complex_dtype = torch.complex128 if self.dtype == torch.float64 else torch.complex64
        self.error_weights = torch.tensor(RADAU_ERROR_WEIGHTS, **like)
        self.lagrange_coefficients = lagrange_coefficients(c).to(self.dtype)
        # Stage increments and step of each row's last accepted step, for extrapolation (h = 0: none yet).
        # Inside this class stage increments are stage-major, (3, B, D): the transformations by T and T^-1
        # are then one (3, 3) x (3, B D) product each, not B products of 3 x 3 by 3 x D.
        self.previous_z = torch.zeros(3, self.rows, self.dim, **like)
        self.previous_h = torch.zeros(self.rows, dtype=torch.float64, device=self.device)
        self.fused = self.dim <= FUSED_MAX_DIM

    def factorize(self, h):
        """LU factors of ``gamma I - h J`` and ``(alpha - i beta) I - h J``, and where either is singular;
        for small rows, the fused iteration's matrices instead (``radau_fused.py``)."""
        if self.fused:
            return FusedNewtonMatrix(self.setup.coefficients.a, self.jacobian, h)
        h_jacobian = h.to(self.dtype)[:, None, None] * self.jacobian
        real_lu, real_pivots, real_info = torch.linalg.lu_factor_ex(GAMMA * self.identity - h_jacobian)
        complex_matrix = ALPHA_MINUS_I_BETA * self.identity.to(self.complex_dtype) - h_jacobian
        complex_lu, complex_pivots, complex_info = torch.linalg.lu_factor_ex(complex_matrix)
        return (real_lu, real_pivots), (complex_lu, complex_pivots), (real_info != 0) | (complex_info != 0)

    def solve_stages(self, h, running) -> StageSolution:
        if self.fused:
            return self.solve_stages_fused(h, running)
        real, complex_, singular = self.current_factors(h)
        y = self.y
        scale = error_scale(self.atol, self.rtol, y.abs())
        hd = h.to(self.dtype)[:, None]
        times = [self.t + offset * h for offset in self.stage_offsets]
        z = self.extrapolate(h)  # (3, B, D)
        w = self.stage_product(self.inverse_transform, z)
        monitor = newton_monitor(running & ~singular, self.tol, scale.dtype)
        norm_divisor = math.sqrt(3 * self.dim)
        for k in range(MAX_ITERATIONS):
            if monitor.all_done():
                break
            slopes = self.field.evaluate_many(times, y + z)
            transformed = self.stage_product(self.inverse_transform, hd * slopes)
            rhs_real = transformed[0] - GAMMA * w[0]
            rhs_complex = torch.complex(transformed[1], transformed[2]) - ALPHA_MINUS_I_BETA * torch.complex(w[1], w[2])
            dw_real = torch.linalg.lu_solve(*real, rhs_real.unsqueeze(-1)).squeeze(-1)
            dw_complex = torch.linalg.lu_solve(*complex_, rhs_complex.unsqueeze(-1)).squeeze(-1)
            dw = torch.stack([dw_real, dw_complex.real, dw_complex.imag])
            dz = self.stage_product(self.transform, dw)
            update = monitor.observe(k, torch.linalg.vector_norm(dz / scale, dim=(0, 2)) / norm_divisor)
            w, z = masked_update(update, w + dw, w, row_dim=1), masked_update(update, z + dz, z, row_dim=1)
        self.nfe += monitor.iterations * 3
        return StageSolution(z=z.transpose(0, 1), converged=monitor.converged & running,
                             iterations=monitor.iterations, rate=monitor.rate, finite=monitor.finite,
                             singular=singular)

    def solve_stages_fused(self, h, running) -> StageSolution:
        """``solve_stages`` with one batched product per iteration (``radau_fused.py``)."""
        matrix = self.current_factors(h)
        y, rows, dim = self.y, self.rows, self.dim
        scale = error_scale(self.atol, self.rtol, y.abs()).repeat(1, 3)  # (B, 3D), as the stages lie
        hd = h.to(self.dtype)[:, None]
        times = torch.stack([self.t + offset * h for offset in self.stage_offsets])
        z = self.extrapolate(h).transpose(0, 1).reshape(rows, 3 * dim)  # (B, 3D), stage by stage
        monitor = newton_monitor(running & ~matrix.singular, self.tol, scale.dtype)
        norm_divisor = math.sqrt(3 * dim)
        for k in range(MAX_ITERATIONS):
            if monitor.all_done():
                break
            slopes = self.field.evaluate_many(times, y + z.view(rows, 3, dim).transpose(0, 1))
            dz = matrix.correction(hd * slopes.transpose(0, 1).reshape(rows, 3 * dim), z)
            update = monitor.observe(k, torch.linalg.vector_norm(dz / scale, dim=1) / norm_divisor)
            z = masked_update(update, z + dz, z)
        self.nfe += monitor.iterations * 3
        return StageSolution(z=z.view(rows, 3, dim), converged=monitor.converged & running,
                             iterations=monitor.iterations, rate=monitor.rate, finite=monitor.finite,
                             singular=matrix.singular)

    @staticmethod
    def stage_product(matrix, stages):
        """``matrix (3, 3)`` applied across the stages of ``(3, B, D)``: one matrix product."""
        return (matrix @ stages.reshape(3, -1)).reshape(stages.shape)

    def error_norm(self, h, y_new, z, converged):
        solve_real = self.real_solver(h)
        hd = h.to(self.dtype)[:, None]
        ze = self.error_weights @ z
        error = solve_real(hd * self.f + ze)
        scale_new = error_scale(self.atol, self.rtol, torch.maximum(self.y.abs(), y_new.abs()))
        norm = rms(error / scale_new)
        refine = converged & self.rejected_before & (norm > 1)
        if bool(refine.any()):
            # After a rejection the estimate is refined once (Hairer & Wanner's "E2").
            f_error = self.evaluate(self.t, self.y + error)
            self.nfe += refine
            refined = solve_real(hd * f_error + ze)
            norm = torch.where(refine, rms(refined / scale_new), norm)
        return norm

    def real_solver(self, h):
        """``rhs -> (gamma I - h J)^-1 rhs`` from this ``h``'s factorization."""
        if self.fused:
            return self.current_factors(h).solve_real
        real = self.current_factors(h)[0]
        return lambda rhs: torch.linalg.lu_solve(*real, rhs.unsqueeze(-1)).squeeze(-1)

    def on_accept(self, accept, h, z):
        self.previous_z = torch.where(accept[None, :, None], z.transpose(0, 1), self.previous_z)
        self.previous_h = torch.where(accept, h, self.previous_h)

    def extrapolate(self, h):
        """Stage increments predicted by the last accepted step's collocation polynomial.

        In the previous step's units its nodes are 0, c1, c2, 1 with values 0, Z1, Z2, Z3;
        the new stages sit at 1 + c_i h / h_prev. (A row with no accepted step yet has
        h_prev = 0 and gets the zero guess.)
        """
        ratio = torch.where(self.previous_h != 0, h / torch.where(self.previous_h != 0, self.previous_h, 1.0), 0.0)
        x = (1 + self.c64[None, :] * ratio[:, None]).to(self.dtype)  # (B, 3)
        powers = torch.stack([torch.ones_like(x), x, x * x, x * x * x], dim=-1)  # (B, 3, 4)
        basis = powers @ self.lagrange_coefficients  # (B, 3 new stages, 3 old stages)
        return torch.einsum("bik,kbd->ibd", basis, self.previous_z) - self.previous_z[-1]
