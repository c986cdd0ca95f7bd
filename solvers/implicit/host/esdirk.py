"""The ESDIRK methods' stage solves and error estimate (``esdirk.py``) for one row on NumPy: the host path's
kernels, under the batched loop (``adaptive.py``) on ``FloatOps``."""

from __future__ import annotations

import math

import numpy as np

from ..adaptive import AdaptiveImplicitRun, StageSolution
from ..esdirk_tableaux import predictor_weights
from ..linear_solve import HostLU
from ..newton import OneRowMonitor
from ..row_ops import FloatOps

error_scale, rms = FloatOps.error_scale, FloatOps.rms


class HostEsdirkRun(AdaptiveImplicitRun):
    ops_type = FloatOps
    max_newton_iterations = 10  # as _EsdirkRun's (its comment says why)

    def __init__(self, setup, t, config, record, tableau):
        super().__init__(setup, t, config, record, tableau)
        self.problem = self.ops.problem
        self.identity = np.eye(self.dim, dtype=self.ops.dtype)
        self.gamma = tableau.gamma
        self.predictor = predictor_weights(tableau)
        self._slopes = None

    @property
    def error_exponent(self):
        return 1.0 / (self.tableau.embedded_order + 1)

    def factorize(self, h):
        """LU of ``I - h gamma J`` (formed as ``iteration_matrix`` forms it)."""
        return HostLU((self.gamma * self.jacobian) * -self.ops.per_row(h) + self.identity)

    def solve_stages(self, h, running) -> StageSolution:
        lu = self.current_factors(h)
        tableau, y = self.tableau, self.y
        scale = error_scale(self.atol, self.rtol, np.abs(y))
        hd = self.ops.per_row(h)
        h_gamma = hd * self.gamma
        h_gamma_safe = (hd if hd != 0 else self.ops.per_row(1.0)) * self.gamma
        slopes, increments = [self.f], [np.zeros_like(y)]
        iterations, rate, finite, converged = 0, math.nan, True, not lu.singular
        for i in range(1, tableau.stages):
            if not converged:  # a failed stage fails the attempt: the later ones are not solved
                break
            explicit = hd * sum(a_ij * slopes[j] for j, a_ij in enumerate(tableau.a[i][:i]) if a_ij != 0)
            w, monitor = self.solve_stage(self.problem.user_time(self.t + tableau.c[i] * h), y + explicit, h_gamma,
                                          self.predict(i, slopes, h_gamma), lu, scale)
            self.nfe += monitor.iterations
            iterations = max(iterations, monitor.iterations)
            if math.isnan(rate) or monitor.rate > rate:
                rate = monitor.rate
            finite &= monitor.finite
            converged = monitor.converged
            increments.append(explicit + w)
            slopes.append(w / h_gamma_safe)
        self._slopes = slopes
        z = np.stack(increments) if converged else None
        return StageSolution(z=z, converged=converged, iterations=iterations, rate=rate, finite=finite,
                             singular=lu.singular)

    def solve_stage(self, time, base, h_gamma, guess, lu, scale):
        """Simplified Newton for ``W = h gamma f(time, base + W)`` with the shared factorization."""
        monitor = OneRowMonitor(False, self.tol, self.max_newton_iterations)
        w = guess
        for k in range(self.max_newton_iterations):
            if monitor.done:
                break
            step = lu.solve(w - h_gamma * self.evaluate(time, base + w))  # minus the correction
            if monitor.observe(k, rms(step / scale)):
                w = w - step
        return w, monitor

    def predict(self, i, slopes, h_gamma):
        return h_gamma * sum(weight * slopes[j] for j, weight in self.predictor[i])

    def error_norm(self, h, y_new, z, converged):
        hd = self.ops.per_row(h)
        estimate = hd * sum(e * k for e, k in zip(self.tableau.b_error, self._slopes) if e != 0)
        filtered = self.current_factors(h).solve(estimate)
        scale_new = error_scale(self.atol, self.rtol, np.maximum(np.abs(self.y), np.abs(y_new)))
        return rms(filtered / scale_new)
