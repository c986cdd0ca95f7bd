"""Adaptive Radau IIA of order 5 for stiff problems, every batch row with its own step.

The method of Hairer & Wanner's RADAU5 (Solving ODEs II, IV.8), vectorised over a
batch of independent rows: each row carries its own time, step size, Jacobian and
controller state, and all rows advance together, one attempted step per
iteration. Per attempt and row:

- the stage equations are solved by simplified Newton (``newton.py``), starting
  from the previous step's collocation polynomial extrapolated forward;
- a Newton failure refreshes a stale Jacobian and retries, or halves the step;
- the embedded error estimate ``(gamma I - h J)^-1 (h f + sum e_i Z_i)`` (refined
  once after a rejection) decides acceptance;
- the step size follows Gustafsson's predictive controller, with a safety factor
  that shrinks with the Newton iterations, and stays as it is (keeping the
  factored Newton matrix) for factors below 1.2 unless the Jacobian is refreshed;
- steps are clamped so that each requested output time is hit exactly.

Dense linear algebra on ``3D x 3D`` matrices per row: meant for states of up to a
few hundred components per row.
"""

from __future__ import annotations

import math

import torch

from .errors import SolverError
from .implicit_method import IMPLICIT_OPTIONS, ImplicitIntegrator, ImplicitSetup
from .implicit_step import StepRecord
from .implicit_tableaux import RADAU_ERROR_WEIGHTS, RADAU_GAMMA, RADAU_IIA_5
from .newton import (MAX_ITERATIONS, StageGrid, effective_rtol, error_scale, iteration_matrix, newton_tolerance, rms,
                     solve_stages)
from .registry import SolveConfig
from .stats import SolveStats
from .validation import check_numeric_options

RADAU_OPTIONS = IMPLICIT_OPTIONS + ("first_step", "max_step")
_NEWTON, _NON_FINITE, _SINGULAR, _ERROR_TEST = 0, 1, 2, 3
_FAILURES = {
    _NEWTON: "Newton's method kept failing to converge",
    _NON_FINITE: "the stage values kept coming out non-finite (nan or inf)",
    _SINGULAR: "the Newton iteration matrix kept being singular",
    _ERROR_TEST: "the error test kept failing",
}
DEFAULT_MAX_STEPS = 100_000
# A step whose stages come out nan/inf is halved and retried, since a field may be
# undefined beyond some domain; but a field that overflows ahead of the state (y' = 60 y
# in float32 near 1e37) makes every longer step fail and the solve crawl until the step
# budget. This many such failures in one row end it instead.
MAX_NON_FINITE_FAILURES = 1000
MIN_FACTOR, MAX_FACTOR = 0.2, 10.0


def _lagrange_coefficients(c: torch.Tensor) -> torch.Tensor:
    """``C[p, k]``: the Lagrange basis of nodes (0, c1, c2, c3) for the nodes c1..c3, as
    coefficients of 1, x, x^2, x^3, so that ``L_k(x) = sum_p x^p C[p, k]``."""
    nodes = torch.cat([torch.zeros(1, dtype=torch.float64), c.detach().cpu().double()])
    vandermonde = torch.stack([nodes ** p for p in range(4)], dim=1)  # (node, power)
    return torch.linalg.inv(vandermonde)[:, 1:].to(c.device)


class Radau5(ImplicitIntegrator):
    per_row_time = True

    def __init__(self):
        super().__init__(RADAU_IIA_5)

    def forward(self, setup: ImplicitSetup, t: torch.Tensor, config: SolveConfig, record: bool):
        check_numeric_options(config.method, config.options, positive=("first_step", "max_step"))
        return _RadauRun(setup, t, config, record).solve()


class _RadauRun:
    """The state of one batched solve; ``solve`` loops until every row reached the last time."""

    def __init__(self, setup: ImplicitSetup, t: torch.Tensor, config: SolveConfig, record: bool):
        self.setup, self.config = setup, config
        self.field = setup.field
        coefficients = setup.coefficients
        self.a, self.c = coefficients.a, coefficients.c
        y = setup.rows.detach()
        self.rows, self.dim = y.shape
        self.dtype, self.device = y.dtype, y.device
        self.times = t.detach().to(torch.float64)
        self.direction = 1.0 if float(self.times[-1]) > float(self.times[0]) else -1.0
        self.rtol, self.atol = effective_rtol(config.rtol, y.dtype), config.atol
        self.tol = newton_tolerance(config.rtol, y.dtype)
        self.max_step = config.options.get("max_step", math.inf)
        self.max_steps = config.options.get("max_steps", DEFAULT_MAX_STEPS)
        self.error_weights = torch.tensor(RADAU_ERROR_WEIGHTS, dtype=self.dtype, device=self.device)
        self.identity = torch.eye(self.dim, dtype=self.dtype, device=self.device)
        self.lagrange_coefficients = _lagrange_coefficients(self.c).to(self.dtype)

        rows = self.rows
        self.t = self.times[0].expand(rows).clone()
        self.y = y
        self.f = self.evaluate(self.t, y)
        if not bool(torch.isfinite(self.f).all()):
            raise SolverError(config.method, float(self.times[0]), "func returned nan or inf at the initial state")
        self.jacobian = self.setup.jacobian(self.t, y)
        self.nfe = torch.full((rows,), 2, dtype=torch.long, device=self.device)  # f and the Jacobian's pass
        self.jacobian_current = torch.ones(rows, dtype=torch.bool, device=self.device)
        self.h_abs = self.initial_step(config.options.get("first_step"))
        self.h_abs_old = torch.full((rows,), math.nan, dtype=torch.float64, device=self.device)
        self.error_old = torch.full_like(self.h_abs_old, math.nan)
        self.rejected_before = torch.zeros(rows, dtype=torch.bool, device=self.device)
        # Stage increments and step of each row's last accepted step, for extrapolation (h = 0: none yet).
        self.previous_z = torch.zeros(rows, 3, self.dim, dtype=self.dtype, device=self.device)
        self.previous_h = torch.zeros(rows, dtype=torch.float64, device=self.device)
        # Why each row's last attempt failed, for the message if the step size underflows.
        self.last_failure = torch.zeros(rows, dtype=torch.long, device=self.device)
        self.non_finite_failures = torch.zeros(rows, dtype=torch.long, device=self.device)
        self.next_output = torch.ones(rows, dtype=torch.long, device=self.device)
        self.outputs = [y] + [torch.zeros_like(y) for _ in range(len(self.times) - 1)]
        self.steps = torch.zeros(rows, dtype=torch.long, device=self.device)
        self.rejected = torch.zeros_like(self.steps)
        # Accepted steps, kept only when a gradient will be taken (see implicit_step).
        self.records: list[StepRecord] | None = [] if record else None

    def evaluate(self, t, y):
        return self.field(t, y)

    # -- the loop ----------------------------------------------------------------------------

    def solve(self):
        attempts = 0
        while True:
            running = self.next_output < len(self.times)
            if not bool(running.any()):
                break
            attempts += 1
            if attempts > self.max_steps:
                self.fail(running, f"step budget exhausted: {self.max_steps} attempted steps; "
                                   "raise options['max_steps']", budget=True)
            self.attempt(running)
        stats = SolveStats(nfe=self.nfe, steps=self.steps, rejected=self.rejected)
        if not self.setup.batched:
            stats = SolveStats(nfe=self.nfe[0], steps=self.steps[0], rejected=self.rejected[0])
        return torch.stack(self.outputs), self.records, stats

    def attempt(self, running):
        target = self.times[self.next_output.clamp(max=len(self.times) - 1)]
        min_step = 10 * (torch.nextafter(self.t, self.t + self.direction * math.inf) - self.t).abs()
        too_small = running & ~(self.h_abs >= min_step)  # a nan step size counts as too small
        if bool(too_small.any()):
            row = int(too_small.nonzero()[0])
            if bool(torch.isnan(self.h_abs[row])):
                self.fail(too_small, "the step size became nan: func returned non-finite values near this time")
            reason = int(self.last_failure[row])
            self.fail(too_small, "step size underflow: " + _FAILURES[reason]
                      + " down to the smallest step this time resolution allows",
                      finite=reason in (_NEWTON, _ERROR_TEST))
        if self.max_step < math.inf:
            # Limits on the step reset the controller's memory, as in RADAU5.
            limited = self.h_abs > self.max_step
            self.h_abs = torch.where(limited, torch.full_like(self.h_abs, self.max_step), self.h_abs)
            self.h_abs_old = torch.where(limited, math.nan, self.h_abs_old)
            self.error_old = torch.where(limited, math.nan, self.error_old)

        # A step that would end within 1e-4 of itself short of the next output time (or
        # beyond it) is stretched or cut to end exactly there, as RADAU5 does at the end of
        # the interval: a sliver step of a few ulps would follow otherwise.
        lands = self.direction * (self.t + 1.0001 * self.direction * self.h_abs - target) >= 0
        t_new = torch.where(lands, target, self.t + self.direction * self.h_abs)
        h = torch.where(running, t_new - self.t, torch.zeros_like(t_new))
        h_abs = h.abs()
        y = self.y
        scale = error_scale(self.atol, self.rtol, y.abs())
        lu, pivots, info = torch.linalg.lu_factor_ex(iteration_matrix(self.a, self.jacobian, h))
        active = running & (info == 0)
        newton = solve_stages(self.field, self.a, StageGrid(self.c, self.t, h, self.dtype), y, self.extrapolate(h),
                              (lu, pivots), scale, self.tol, active)
        self.nfe += newton.iterations * 3
        failed = running & ~newton.converged
        if bool(failed.any()):
            self.newton_failed(failed, newton, info, h_abs)

        converged = running & newton.converged
        if not bool(converged.any()):
            return
        z = newton.z
        y_new = y + z[:, -1]
        error_lu = torch.linalg.lu_factor(RADAU_GAMMA * self.identity - h.to(self.dtype)[:, None, None] * self.jacobian)
        ze = torch.einsum("i,bid->bd", self.error_weights, z)
        hd = h.to(self.dtype)[:, None]
        error = torch.linalg.lu_solve(*error_lu, (hd * self.f + ze)[..., None])[..., 0]
        scale_new = error_scale(self.atol, self.rtol, torch.maximum(y.abs(), y_new.abs()))
        error_norm = rms(error / scale_new)
        refine = converged & self.rejected_before & (error_norm > 1)
        if bool(refine.any()):
            # After a rejection the estimate is refined once (Hairer & Wanner's "E2").
            f_err = self.evaluate(self.t, y + error)
            self.nfe += refine
            refined = torch.linalg.lu_solve(*error_lu, (hd * f_err + ze)[..., None])[..., 0]
            error_norm = torch.where(refine, rms(refined / scale_new), error_norm)
        error_norm = error_norm.to(torch.float64)
        safety = 0.9 * (2 * MAX_ITERATIONS + 1) / (2 * MAX_ITERATIONS + newton.iterations.to(torch.float64))
        factor = self.predicted_factor(h_abs, error_norm)

        reject = converged & (error_norm > 1)
        self.last_failure = torch.where(reject, _ERROR_TEST, self.last_failure)
        self.h_abs = torch.where(reject, h_abs * torch.clamp(safety * factor, min=MIN_FACTOR), self.h_abs)
        self.rejected_before |= reject
        self.rejected += reject

        accept = converged & (error_norm <= 1)
        if bool(accept.any()):
            self.accept(accept, h, h_abs, y_new, z, newton, error_norm, safety * factor, lands)

    def newton_failed(self, failed, newton, info, h_abs):
        """A stale Jacobian is refreshed and the same step retried; with a current one the step is halved."""
        stale = failed & ~self.jacobian_current
        if bool(stale.any()):
            self.jacobian = torch.where(stale[:, None, None], self.setup.jacobian(self.t, self.y), self.jacobian)
            self.nfe += stale
            self.jacobian_current |= stale
        halve = failed & ~stale
        self.h_abs = torch.where(halve, 0.5 * h_abs, self.h_abs)
        self.rejected += halve
        cause = torch.where(info != 0, _SINGULAR, torch.where(newton.finite, _NEWTON, _NON_FINITE))
        self.last_failure = torch.where(failed, cause, self.last_failure)
        self.non_finite_failures += failed & (cause == _NON_FINITE)
        too_many = self.non_finite_failures > MAX_NON_FINITE_FAILURES
        if bool(too_many.any()):
            self.fail(too_many, f"the stage values came out non-finite (nan or inf) in {MAX_NON_FINITE_FAILURES} "
                                "attempted steps: func returns nan or inf just ahead of the solution")

    def accept(self, accept, h, h_abs, y_new, z, newton, error_norm, factor, lands):
        recompute = accept & (newton.iterations > 2) & (newton.rate > 1e-3)
        factor = torch.clamp(factor, max=MAX_FACTOR)
        factor = torch.where(~recompute & (factor < 1.2), torch.ones_like(factor), factor)
        t_new = self.t + h
        reached = accept & lands
        t_new = torch.where(reached, self.times[self.next_output.clamp(max=len(self.times) - 1)], t_new)
        if self.records is not None:
            self.records.append(StepRecord(t=self.t.clone(), h=torch.where(accept, h, 0.0), y=self.y,
                                           z=torch.where(accept[:, None, None], z, 0.0),
                                           output=torch.where(reached, self.next_output, -1)))
        self.h_abs_old = torch.where(accept, h_abs, self.h_abs_old)
        self.error_old = torch.where(accept, error_norm, self.error_old)
        # A step cut short to land on an output says little about the step size the
        # solution allows: the next step starts from the uncut proposal if that is larger.
        next_h = h_abs * factor
        next_h = torch.where(reached & (h_abs < self.h_abs), torch.maximum(next_h, self.h_abs), next_h)
        self.h_abs = torch.where(accept, next_h, self.h_abs)
        self.t = torch.where(accept, t_new, self.t)
        self.y = torch.where(accept[:, None], y_new, self.y)
        self.f = torch.where(accept[:, None], self.evaluate(self.t, self.y), self.f)
        self.nfe += accept
        if bool(recompute.any()):
            self.jacobian = torch.where(recompute[:, None, None], self.setup.jacobian(self.t, self.y), self.jacobian)
            self.nfe += recompute
        self.jacobian_current = torch.where(accept, recompute, self.jacobian_current)
        self.previous_z = torch.where(accept[:, None, None], z, self.previous_z)
        self.previous_h = torch.where(accept, h, self.previous_h)
        self.rejected_before &= ~accept
        self.steps += accept
        if bool(reached.any()):
            for index in self.next_output[reached].unique().tolist():
                self.outputs[index] = torch.where((reached & (self.next_output == index))[:, None], self.y,
                                                  self.outputs[index])
            self.next_output += reached

    # -- pieces ------------------------------------------------------------------------------

    def predicted_factor(self, h_abs, error_norm):
        """Gustafsson's predictive controller (one-step form until there is a history)."""
        with_history = ~torch.isnan(self.h_abs_old) & ~torch.isnan(self.error_old) & (error_norm > 0)
        multiplier = torch.where(with_history,
                                 h_abs / self.h_abs_old * (self.error_old / error_norm) ** 0.25,
                                 torch.ones_like(h_abs))
        return torch.clamp(multiplier, max=1.0) * error_norm ** -0.25

    def extrapolate(self, h):
        """Stage increments predicted by the last accepted step's collocation polynomial.

        In the previous step's units its nodes are 0, c1, c2, 1 with values 0, Z1, Z2, Z3;
        the new stages sit at 1 + c_i h / h_prev. (A row with no accepted step yet has
        h_prev = 0 and gets the zero guess.)
        """
        ratio = torch.where(self.previous_h != 0, h / torch.where(self.previous_h != 0, self.previous_h, 1.0), 0.0)
        x = (1 + self.c.to(torch.float64)[None, :] * ratio[:, None]).to(self.dtype)  # (B, 3)
        powers = torch.stack([torch.ones_like(x), x, x * x, x * x * x], dim=-1)  # (B, 3, 4)
        basis = powers @ self.lagrange_coefficients  # (B, 3 new stages, 3 old stages)
        return torch.einsum("bik,bkd->bid", basis, self.previous_z) - self.previous_z[:, -1:, :]

    def initial_step(self, first_step):
        if first_step is not None:
            return torch.full((self.rows,), float(first_step), dtype=torch.float64, device=self.device)
        # Hairer, Norsett & Wanner's starting step (I, II.4), for an error estimator of order 3.
        interval = float((self.times[-1] - self.times[0]).abs())
        scale = error_scale(self.atol, self.rtol, self.y.abs())
        d0, d1 = rms(self.y / scale).double(), rms(self.f / scale).double()
        h0 = torch.where((d0 < 1e-5) | (d1 < 1e-5), torch.full_like(d0, 1e-6), 0.01 * d0 / d1).clamp(max=interval)
        y1 = self.y + (self.direction * h0).to(self.dtype)[:, None] * self.f
        f1 = self.evaluate(self.t + self.direction * h0, y1)
        self.nfe += 1
        d2 = rms((f1 - self.f) / scale).double() / h0
        small = (d1 <= 1e-15) & (d2 <= 1e-15)
        h1 = torch.where(small, torch.clamp(h0 * 1e-3, min=1e-6),
                         (0.01 / torch.maximum(d1, d2)) ** (1 / 4))
        return torch.minimum(torch.minimum(100 * h0, h1), torch.full_like(h0, min(interval, self.max_step)))

    def fail(self, rows_failed, cause, budget=False, finite=False):
        row = int(rows_failed.nonzero()[0])
        where = f" (batch row {row}, {int(rows_failed.sum())} of {self.rows} rows failed)" if self.setup.batched else ""
        raise SolverError(self.config.method, float(self.t[row]), cause + where, budget=budget, finite=finite)
