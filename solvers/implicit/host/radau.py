"""radau5's stage solve and error estimate (``radau.py``) for one row on NumPy: the host path's kernels.

The loop is the batched one's (``adaptive.py``), on ``FloatOps``; only the stage solves differ, since on a
row of a few components NumPy's and LAPACK's calls cost a fraction of torch's dispatch.
"""

from __future__ import annotations

import math

import numpy as np

from ..adaptive import AdaptiveImplicitRun, StageSolution
from ..linear_solve import HostLU
from ..newton import MAX_ITERATIONS, OneRowMonitor
from ..radau_algebra import ALPHA_MINUS_I_BETA, GAMMA, TRANSFORM, lagrange_coefficients
from ..row_ops import FloatOps
from ..tableaux import RADAU_ERROR_WEIGHTS


class HostRadauRun(AdaptiveImplicitRun):
    ops_type = FloatOps
    error_exponent = 0.25  # the error estimate is of order 3

    def __init__(self, setup, t, config, record, tableau):
        super().__init__(setup, t, config, record, tableau)
        self.problem, dtype = self.ops.problem, self.ops.dtype
        c = setup.coefficients.c
        self.stage_offsets = [float(cj) for cj in c.tolist()]
        self.c64 = c.double().numpy()
        self.identity = np.eye(self.dim, dtype=dtype)
        self.transform = TRANSFORM.astype(dtype)
        self.inverse_transform = np.linalg.inv(TRANSFORM).astype(dtype)
        self.complex_dtype = np.complex128 if dtype == np.float64 else np.complex64
        self.error_weights = np.array(RADAU_ERROR_WEIGHTS, dtype=dtype)
        self.lagrange_coefficients = lagrange_coefficients(c).to(setup.rows.dtype).numpy()
        # The last accepted step's stage increments (stage-major, (3, D)) and size (0: none yet).
        self.previous_z = np.zeros((3, self.dim), dtype=dtype)
        self.previous_h = 0.0

    def factorize(self, h):
        """LU of ``gamma I - h J`` and of ``(alpha - i beta) I - h J``, and whether either is singular."""
        h_jacobian = self.ops.per_row(h) * self.jacobian
        real = HostLU(GAMMA * self.identity - h_jacobian)
        complex_ = HostLU(ALPHA_MINUS_I_BETA * self.identity.astype(self.complex_dtype) - h_jacobian)
        return real, complex_, real.singular or complex_.singular

    def solve_stages(self, h, running) -> StageSolution:
        real, complex_, singular = self.current_factors(h)
        y = self.y
        scale = FloatOps.error_scale(self.atol, self.rtol, np.abs(y))
        hd = self.ops.per_row(h)
        times = self.problem.stage_times([self.t + offset * h for offset in self.stage_offsets])
        z = self.extrapolate(h)
        w = self.inverse_transform @ z
        monitor = OneRowMonitor(singular, self.tol)
        norm_divisor = math.sqrt(3 * self.dim)
        for k in range(MAX_ITERATIONS):
            if monitor.done:
                break
            slopes = self.problem.many(times, y + z)
            transformed = self.inverse_transform @ (hd * slopes)
            rhs_real = transformed[0] - GAMMA * w[0]
            rhs_complex = (transformed[1] + 1j * transformed[2]) - ALPHA_MINUS_I_BETA * (w[1] + 1j * w[2])
            dw_complex = complex_.solve(rhs_complex.astype(self.complex_dtype, copy=False))
            dw = np.empty_like(w)  # (filled row by row: np.stack costs several times as much here)
            dw[0], dw[1], dw[2] = real.solve(rhs_real), dw_complex.real, dw_complex.imag
            dz = self.transform @ dw
            scaled = (dz / scale).reshape(-1)
            if monitor.observe(k, float(np.sqrt(np.dot(scaled, scaled)) / norm_divisor)):
                w, z = w + dw, z + dz
        self.nfe += monitor.iterations * 3
        return StageSolution(z=z, converged=monitor.converged, iterations=monitor.iterations, rate=monitor.rate,
                             finite=monitor.finite, singular=singular)

    def error_norm(self, h, y_new, z, converged):
        real = self.current_factors(h)[0]
        hd = self.ops.per_row(h)
        ze = self.error_weights @ z
        error = real.solve(hd * self.f + ze)
        scale_new = FloatOps.error_scale(self.atol, self.rtol, np.maximum(np.abs(self.y), np.abs(y_new)))
        norm = FloatOps.rms(error / scale_new)
        if self.rejected_before and norm > 1:  # refined once after a rejection (Hairer & Wanner's "E2")
            f_error = self.evaluate(self.t, self.y + error)
            self.nfe += 1
            norm = FloatOps.rms(real.solve(hd * f_error + ze) / scale_new)
        return norm

    def on_accept(self, accept, h, z):
        self.previous_z, self.previous_h = z, h

    def extrapolate(self, h):
        """The last accepted step's collocation polynomial at the new stages (``_RadauRun.extrapolate``)."""
        ratio = h / self.previous_h if self.previous_h != 0 else 0.0
        x = (1 + self.c64 * ratio).astype(self.ops.dtype)
        powers = np.empty((3, 4), dtype=self.ops.dtype)  # 1, x, x^2, x^3 (x * x * x, as the batched loop rounds it)
        powers[:, 0], powers[:, 1], powers[:, 2] = 1, x, x * x
        powers[:, 3] = powers[:, 2] * x
        return (powers @ self.lagrange_coefficients) @ self.previous_z - self.previous_z[-1]
