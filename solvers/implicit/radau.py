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
from .method import IMPLICIT_OPTIONS, ImplicitIntegrator
from .linear_solve import BatchedLU
from .radau_fused import FUSED_MAX_DIM, FusedIteration, FusedNewtonMatrix
from .radau_algebra import ALPHA_MINUS_I_BETA, GAMMA, TRANSFORM, lagrange_coefficients
from .tableaux import RADAU_ERROR_WEIGHTS, RADAU_IIA_5
from .newton import MAX_ITERATIONS, error_scale, newton_monitor, masked_update, rms
from .host.radau import HostRadauRun

RADAU_OPTIONS = IMPLICIT_OPTIONS + ("first_step", "max_step")
__all__ = ["DEFAULT_MAX_STEPS", "RADAU_OPTIONS", "Radau5"]  # radau5's step budget, as the registry states it


class _RadauRun(AdaptiveImplicitRun):
    """radau5's stage kernels for a batch: the split form's two ``D x D`` systems, or for small rows the fused
    iteration's one product (``radau_fused.py``), behind one Newton iteration."""

    error_exponent = 0.25  # the error estimate is of order 3

    def __init__(self, setup, t, config, record, tableau):
        super().__init__(setup, t, config, record, tableau)
        c = setup.coefficients.c
        self.stage_offsets = [float(cj) for cj in c.tolist()]
        self.c64 = c.to(torch.float64)
        like = dict(dtype=self.dtype, device=self.device)
        self.identity = torch.eye(self.dim, **like)
        self.transform = torch.tensor(TRANSFORM, **like)
        self.inverse_transform = torch.tensor(np.linalg.inv(TRANSFORM), **like)
        self.complex_dtype = torch.complex128 if self.dtype == torch.float64 else torch.complex64
        self.error_weights = torch.tensor(RADAU_ERROR_WEIGHTS, **like)
        self.lagrange_coefficients = lagrange_coefficients(c).to(self.dtype)
        # Stage increments and step of each row's last accepted step, for extrapolation (h = 0: none yet).
        # Stage increments here are stage-major, (3, B, D): the transformations by T and T^-1 are then one
        # (3, 3) x (3, B D) product each, not B products of 3 x 3 by 3 x D.
        self.previous_z = torch.zeros(3, self.rows, self.dim, **like)
        self.previous_h = torch.zeros(self.rows, dtype=torch.float64, device=self.device)
        self.fused = self.dim <= FUSED_MAX_DIM

    def factorize(self, h):
        """The Newton matrices for ``h``: ``SplitNewtonMatrices``, or for small rows ``FusedNewtonMatrix``."""
        if self.fused:
            return FusedNewtonMatrix(self.setup.coefficients.a, self.jacobian, h)
        return SplitNewtonMatrices(self.jacobian, h, self.identity, self.complex_dtype)

    def solve_stages(self, h, running) -> StageSolution:
        matrices = self.current_factors(h)
        y = self.y
        scale = error_scale(self.atol, self.rtol, y.abs())
        hd = h.to(self.dtype)[:, None]
        if self.fused:
            iteration = FusedIteration(matrices, self.extrapolate(h), scale)
        else:
            iteration = SplitIteration(matrices, self.transform, self.inverse_transform, self.extrapolate(h), scale)
        times = iteration.stage_times([self.t + offset * h for offset in self.stage_offsets])
        monitor = newton_monitor(running & ~matrices.singular, self.tol, scale.dtype)
        norm_divisor = math.sqrt(3 * self.dim)
        for k in range(MAX_ITERATIONS):
            if monitor.all_done():
                break
            slopes = self.field.evaluate_many(times, y + iteration.stages())
            iteration.take(monitor.observe(k, iteration.correct(hd * slopes) / norm_divisor))
        self.nfe += monitor.iterations * 3
        return StageSolution(z=iteration.increments(), converged=monitor.converged & running,
                             iterations=monitor.iterations, rate=monitor.rate, finite=monitor.finite,
                             singular=matrices.singular)

    def error_norm(self, h, y_new, z, converged):
        real = self.current_factors(h).real
        hd = h.to(self.dtype)[:, None]
        ze = self.error_weights @ z
        error = real.solve(hd * self.f + ze)
        scale_new = error_scale(self.atol, self.rtol, torch.maximum(self.y.abs(), y_new.abs()))
        norm = rms(error / scale_new)
        refine = converged & self.rejected_before & (norm > 1)
        if bool(refine.any()):
            # After a rejection the estimate is refined once (Hairer & Wanner's "E2").
            f_error = self.evaluate(self.t, self.y + error)
            self.nfe += refine
            refined = real.solve(hd * f_error + ze)
            norm = torch.where(refine, rms(refined / scale_new), norm)
        return norm

    def on_accept(self, accept, h, z):
        self.previous_z = torch.where(accept[None, :, None], z.transpose(0, 1), self.previous_z)
        self.previous_h = torch.where(accept, h, self.previous_h)

    def extrapolate(self, h):
        """Stage increments (``(3, B, D)``) predicted by the last accepted step's collocation polynomial.

        In the previous step's units its nodes are 0, c1, c2, 1 with values 0, Z1, Z2, Z3;
        the new stages sit at 1 + c_i h / h_prev. (A row with no accepted step yet has
        h_prev = 0 and gets the zero guess.)
        """
        ratio = torch.where(self.previous_h != 0, h / torch.where(self.previous_h != 0, self.previous_h, 1.0), 0.0)
        x = (1 + self.c64[None, :] * ratio[:, None]).to(self.dtype)  # (B, 3)
        powers = torch.stack([torch.ones_like(x), x, x * x, x * x * x], dim=-1)  # (B, 3, 4)
        basis = powers @ self.lagrange_coefficients  # (B, 3 new stages, 3 old stages)
        return torch.einsum("bik,kbd->ibd", basis, self.previous_z) - self.previous_z[-1]


class SplitNewtonMatrices:
    """LU factors of ``gamma I - h J`` (``real``) and ``(alpha - i beta) I - h J`` (``complex_``), and where
    either is singular."""

    def __init__(self, jacobian, h, identity, complex_dtype):
        h_jacobian = h.to(jacobian.dtype)[:, None, None] * jacobian
        self.real = BatchedLU(GAMMA * identity - h_jacobian)
        self.complex_ = BatchedLU(ALPHA_MINUS_I_BETA * identity.to(complex_dtype) - h_jacobian)
        self.singular = self.real.singular | self.complex_.singular


class SplitIteration:
    """One attempt's Newton iterate in the split form: ``Z`` and ``W = T^-1 Z``, stage-major ``(3, B, D)``."""

    def __init__(self, matrices: SplitNewtonMatrices, transform, inverse_transform, z, scale):
        self.matrices, self.transform, self.inverse_transform = matrices, transform, inverse_transform
        self.z, self.w, self.scale = z, self.stage_product(inverse_transform, z), scale

    @staticmethod
    def stage_times(times: list):
        return times

    @staticmethod
    def stage_product(matrix, stages):
        """``matrix (3, 3)`` applied across the stages of ``(3, B, D)``: one matrix product."""
        return (matrix @ stages.reshape(3, -1)).reshape(stages.shape)

    def stages(self):
        return self.z

    def correct(self, h_slopes):
        """Solve for the correction from ``h F`` (``(3, B, D)``); its norm per row, scaled."""
        transformed = self.stage_product(self.inverse_transform, h_slopes)
        w = self.w
        rhs_real = transformed[0] - GAMMA * w[0]
        rhs_complex = torch.complex(transformed[1], transformed[2]) - ALPHA_MINUS_I_BETA * torch.complex(w[1], w[2])
        dw_real = self.matrices.real.solve(rhs_real)
        dw_complex = self.matrices.complex_.solve(rhs_complex)
        self.dw = torch.stack([dw_real, dw_complex.real, dw_complex.imag])
        self.dz = self.stage_product(self.transform, self.dw)
        return torch.linalg.vector_norm(self.dz / self.scale, dim=(0, 2))

    def take(self, update):
        self.w = masked_update(update, self.w + self.dw, self.w, row_dim=1)
        self.z = masked_update(update, self.z + self.dz, self.z, row_dim=1)

    def increments(self):
        return self.z.transpose(0, 1)


class Radau5(ImplicitIntegrator):
    per_row_time = True
    batched_run, host_run = _RadauRun, HostRadauRun

    def __init__(self):
        super().__init__(RADAU_IIA_5)
