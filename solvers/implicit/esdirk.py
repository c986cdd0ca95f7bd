"""Adaptive ESDIRK methods (Kvaerno 3(2) and 5(4)) for stiff problems, every batch row with its own step.

An ESDIRK step solves its stages one after another, each a ``D x D`` system:

    Z_i = E_i + h gamma f(t + c_i h, y + Z_i),    E_i = h sum_{j<i} a_ij k_j,

where ``k_j`` are the earlier stages' slopes (``k_0 = f(t, y)``, the explicit first
stage). Against radau5's coupled ``3D x 3D`` system this is what large states (a
neural ODE's latent field) want: every stage shares one factorization of
``I - h gamma J``, made again only when ``h`` or the Jacobian changes. Per attempt
and row:

- each stage is solved by simplified Newton, starting from its slope predicted
  from the first stages' (``predictor_weights``);
- a stage's slope is taken from its equation, ``k_i = (Z_i - E_i) / (h gamma)``,
  not from another evaluation of ``f`` (Hairer & Wanner's advice for stiff problems,
  IV.8: it does not amplify Newton's residual through a stiff ``J``);
- the embedded estimate ``err = h sum_i (b_i - b_hat_i) k_i`` is filtered through
  ``(I - h gamma J)^-1`` (Hairer & Wanner IV.8, as for radau5), so that stiff
  components do not reject steps that the solution allows.

The adaptive loop, controller and output landing are radau5's
(``adaptive.py``); gradients come from ``step`` as for every
in-house implicit method.
"""

from __future__ import annotations


import torch

from .adaptive import AdaptiveImplicitRun, StageSolution
from .esdirk_tableaux import predictor_weights
from .method import ImplicitIntegrator
from .krylov import gmres
from .linear_solve import BatchedLU
from .newton import error_scale, iteration_matrix, newton_monitor, masked_update, rms
from .radau import RADAU_OPTIONS
from .host.esdirk import HostEsdirkRun

# options["jvp"]: jvp(t, y, v) -> J v, for states too large to factor (see docs/solvers.md for the limits).
ESDIRK_OPTIONS = RADAU_OPTIONS + ("jvp",)
NEWTON_KRYLOV_RTOL = 1e-6


class _EsdirkRun(AdaptiveImplicitRun):
    """An ESDIRK method's stage kernels for a batch: each stage's Newton on torch's LU, or by GMRES without a
    Jacobian matrix (``options["jvp"]``)."""

    # Ten, not RADAU5's six: each stage starts from a cruder guess than radau5's (docs/solvers.md, kvaerno5).
    max_newton_iterations = 10

    def __init__(self, setup, t, config, record, tableau):
        super().__init__(setup, t, config, record, tableau)
        self.gamma = tableau.gamma
        self.predictor = predictor_weights(tableau)
        self.diagonal = torch.tensor([[tableau.gamma]], dtype=self.dtype, device=self.device)
        self._slopes = None

    @property
    def error_exponent(self):
        return 1.0 / (self.tableau.embedded_order + 1)

    def factorize(self, h):
        """LU of ``I - h gamma J`` (None without a matrix: options["jvp"])."""
        if self.matrix_free:
            return None
        return BatchedLU(iteration_matrix(self.diagonal, self.jacobian, h))

    def solve_stages(self, h, running) -> StageSolution:
        lu = self.current_factors(h)
        singular = torch.zeros(self.rows, dtype=torch.bool, device=self.device) if lu is None else lu.singular
        tableau, y = self.tableau, self.y
        scale = error_scale(self.atol, self.rtol, y.abs())
        hd = h.to(self.dtype)[:, None]
        h_gamma = hd * self.gamma
        h_gamma_safe = torch.where(hd == 0, torch.ones_like(hd), hd) * self.gamma  # rows not stepping: h = 0
        active = running & ~singular
        slopes, increments = [self.f], [torch.zeros_like(y)]
        iterations = torch.zeros(self.rows, dtype=torch.long, device=self.device)
        rate = torch.full((self.rows,), float("nan"), dtype=self.dtype, device=self.device)
        finite = torch.ones_like(running)
        for i in range(1, tableau.stages):
            explicit = hd * sum(a_ij * slopes[j] for j, a_ij in enumerate(tableau.a[i][:i]) if a_ij != 0)
            w, newton = self.solve_stage(self.t + tableau.c[i] * h, y + explicit, h_gamma,
                                         self.predict(i, slopes, h_gamma), lu, scale, active)
            self.nfe += newton.iterations
            iterations = torch.maximum(iterations, newton.iterations)
            rate = torch.where(torch.isnan(rate) | (newton.rate > rate), newton.rate, rate)
            finite &= newton.finite
            active = active & newton.converged
            increments.append(explicit + w)
            slopes.append(w / h_gamma_safe)
        self._slopes = slopes
        return StageSolution(z=torch.stack(increments, dim=1), converged=active, iterations=iterations, rate=rate,
                             finite=finite, singular=singular)

    def solve_stage(self, time, base, h_gamma, guess, lu, scale, active):
        """Simplified Newton for one stage, ``W = h gamma f(time, base + W)`` (``W = Z_i - E_i``), with the
        shared factorization of ``I - h gamma J``: ``(W, monitor)``."""
        monitor = newton_monitor(active, self.tol, scale.dtype, self.max_newton_iterations)
        w = guess
        for k in range(self.max_newton_iterations):
            if monitor.all_done():
                break
            residual = w - h_gamma * self.field(time, base + w)
            if lu is None:  # Newton-Krylov: J v at the current iterate, the system solved by GMRES
                stage = base + w
                step = self.krylov(lambda v, stage=stage: v - h_gamma * self.setup.jacobian.product(time, stage, v),
                                   residual)
            else:
                step = lu.solve(residual)  # minus the correction
            w = masked_update(monitor.observe(k, rms(step / scale)), w - step, w)
        return w, monitor

    @staticmethod
    def krylov(operator, rhs):
        """``operator^-1 rhs`` by GMRES, to a relative residual of 1e-6: Newton's own iteration absorbs
        what an inexact solve leaves, as it absorbs the simplified Newton matrix's."""
        return gmres(operator, rhs, rtol=NEWTON_KRYLOV_RTOL).x

    def predict(self, i, slopes, h_gamma):
        """Newton's start for ``h gamma k_i``: the slopes of the first stages interpolated in ``c`` (see
        ``predictor_weights``)."""
        return h_gamma * sum(weight * slopes[j] for j, weight in self.predictor[i])

    def error_norm(self, h, y_new, z, converged):
        lu = self.current_factors(h)
        hd = h.to(self.dtype)[:, None]
        estimate = hd * sum(e * k for e, k in zip(self.tableau.b_error, self._slopes) if e != 0)
        if lu is None:
            h_gamma = hd * self.gamma
            filtered = self.krylov(lambda v: v - h_gamma * self.setup.jacobian.product(self.t, self.y, v), estimate)
        else:
            filtered = lu.solve(estimate)
        scale_new = error_scale(self.atol, self.rtol, torch.maximum(self.y.abs(), y_new.abs()))
        return rms(filtered / scale_new)


class Esdirk(ImplicitIntegrator):
    """An adaptive ESDIRK method given by its tableau (``Esdirk(KVAERNO5)``)."""

    per_row_time = True
    batched_run, host_run = _EsdirkRun, HostEsdirkRun
