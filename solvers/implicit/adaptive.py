"""The adaptive loop that radau5 and the ESDIRK methods share, every batch row with its own step.

Vectorised over a batch of independent rows: each row carries its own time, step
size, Jacobian and controller state, and all rows advance together, one attempted
step per iteration. Per attempt and row, a method (a subclass) solves its stages
and estimates the local error; this loop does the rest, as Hairer & Wanner's
RADAU5 (Solving ODEs II, IV.8) does it:

- a Newton failure refreshes a stale Jacobian and retries, or halves the step;
- the step size follows Gustafsson's predictive controller, with a safety factor
  that shrinks with the Newton iterations, and stays as it is (keeping the
  factored Newton matrix) for factors below 1.2 unless the Jacobian is refreshed;
- steps are clamped so that each requested output time is hit exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..errors import SolverError
from .method import ImplicitSetup
from .implicit_function_gradients import StepRecord
from .newton import MAX_ITERATIONS, effective_rtol, error_scale, newton_tolerance, rms
from ..registry import SolveConfig
from ..stats import ImplicitStats

NEWTON, NON_FINITE, SINGULAR, ERROR_TEST = 0, 1, 2, 3
FAILURE_CAUSES = {
    NEWTON: "Newton's method kept failing to converge",
    NON_FINITE: "the stage values kept coming out non-finite (nan or inf)",
    SINGULAR: "the Newton iteration matrix kept being singular",
    ERROR_TEST: "the error test kept failing",
}
DEFAULT_MAX_STEPS = 100_000
# A step whose stages come out nan/inf is halved and retried, since a field may be
# undefined beyond some domain; but a field that overflows ahead of the state (y' = 60 y
# in float32 near 1e37) makes every longer step fail and the solve crawl until the step
# budget. This many such failures in one row end it instead.
MAX_NON_FINITE_FAILURES = 1000
MIN_FACTOR, MAX_FACTOR = 0.2, 10.0


@dataclass
class StageSolution:
    """What a method's stage solve gives the loop, per row."""

    z: torch.Tensor  # (B, s, D) stage increments; the step's result is y + z[:, -1] (stiffly accurate)
    converged: torch.Tensor  # (B,) bool
    iterations: torch.Tensor  # (B,) long: Newton iterations (the most of any stage)
    rate: torch.Tensor  # (B,) the last contraction rate (nan if none)
    finite: torch.Tensor  # (B,) False where f returned nan/inf
    singular: torch.Tensor  # (B,) True where the iteration matrix could not be factored


class AdaptiveImplicitRun:
    """The state of one batched solve; ``solve`` loops until every row reached the last time.

    Subclasses set ``error_exponent`` (1 / (order of the error estimate + 1)), may set
    ``max_newton_iterations``, and implement ``solve_stages``, ``error_norm`` and
    ``factorize`` (their Newton matrices' factorization, which ``current_factors`` keeps while
    ``h`` and the Jacobian stay the same); ``on_accept`` lets them keep what they reuse
    between steps.
    """

    error_exponent: float
    max_newton_iterations = MAX_ITERATIONS  # per stage system

    def __init__(self, setup: ImplicitSetup, t: torch.Tensor, config: SolveConfig, record: bool):
        self.setup, self.config = setup, config
        self.field = setup.field
        y = setup.rows.detach()
        self.rows, self.dim = y.shape
        self.dtype, self.device = y.dtype, y.device
        self.times = t.detach().to(torch.float64)
        self.direction = 1.0 if float(self.times[-1]) > float(self.times[0]) else -1.0
        self.rtol, self.atol = effective_rtol(config.rtol, y.dtype), config.atol
        self.tol = newton_tolerance(config.rtol, y.dtype)
        self.max_step = config.options.get("max_step", math.inf)
        self.max_steps = config.options.get("max_steps", DEFAULT_MAX_STEPS)
        self.identity = torch.eye(self.dim, dtype=self.dtype, device=self.device)

        rows = self.rows
        self.t = self.times[0].expand(rows).clone()
        self.y = y
        self.f = self.evaluate(self.t, y)
        if not bool(torch.isfinite(self.f).all()):
            raise SolverError(config.method, float(self.times[0]), "func returned nan or inf at the initial state")
        # With options["jvp"] there is no Jacobian to keep: products are taken where they are needed.
        self.matrix_free = setup.jacobian.matrix_free
        self._current_factors = None  # (h, factorize(h)) of the last factorization
        self.nfe = torch.full((rows,), 1 if self.matrix_free else 2, dtype=torch.long, device=self.device)
        self.jacobian = None if self.matrix_free else self.new_jacobian(self.t, y)  # +1 above: its pass
        self.jacobian_current = torch.ones(rows, dtype=torch.bool, device=self.device)  # at this step's start
        self.h_abs = self.initial_step(config.options.get("first_step"))
        self.h_abs_old = torch.full((rows,), math.nan, dtype=torch.float64, device=self.device)
        self.error_old = torch.full_like(self.h_abs_old, math.nan)
        self.rejected_before = torch.zeros(rows, dtype=torch.bool, device=self.device)
        # Why each row's last attempt failed, for the message if the step size underflows.
        self.last_failure = torch.zeros(rows, dtype=torch.long, device=self.device)
        self.non_finite_failures = torch.zeros(rows, dtype=torch.long, device=self.device)
        self.next_output = torch.ones(rows, dtype=torch.long, device=self.device)
        self.outputs = [y] + [torch.zeros_like(y) for _ in range(len(self.times) - 1)]
        self.steps = torch.zeros(rows, dtype=torch.long, device=self.device)
        self.rejected = torch.zeros_like(self.steps)
        # Accepted steps, kept only when a gradient will be taken (see implicit_function_gradients.py).
        self.records: list[StepRecord] | None = [] if record else None

    def evaluate(self, t, y):
        return self.field(t, y)

    def refresh_jacobian(self, rows):
        """A fresh Jacobian at the current state of ``rows`` (one evaluation each)."""
        if self.matrix_free:
            return
        self.jacobian = torch.where(rows[:, None, None], self.new_jacobian(self.t, self.y), self.jacobian)
        self.nfe += rows

    def new_jacobian(self, t, y):
        """A fresh Jacobian; where a row takes it is the caller's business (it costs one evaluation there)."""
        jacobian = self.setup.jacobian(t, y)
        self._current_factors = None  # factors made from the old Jacobian are stale
        return jacobian

    def current_factors(self, h: torch.Tensor):
        """``factor(h)``, made again only when ``h`` or the Jacobian changed."""
        if self._current_factors is not None and torch.equal(self._current_factors[0], h):
            return self._current_factors[1]
        factors = self.factorize(h)
        self._current_factors = (h, factors)
        return factors

    # -- what a method provides --------------------------------------------------------------

    def solve_stages(self, h: torch.Tensor, running: torch.Tensor) -> StageSolution:
        raise NotImplementedError

    def error_norm(self, h: torch.Tensor, y_new: torch.Tensor, z: torch.Tensor, converged: torch.Tensor):
        raise NotImplementedError

    def on_accept(self, accept: torch.Tensor, h: torch.Tensor, z: torch.Tensor):
        """Called with the accepted rows before the state moves on."""

    def factorize(self, h: torch.Tensor):
        raise NotImplementedError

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
        jacobian = self.setup.jacobian
        counts = dict(nfe=self.nfe, steps=self.steps, rejected=self.rejected)
        if not self.setup.batched:
            counts = {key: value[0] for key, value in counts.items()}
        stats = ImplicitStats(**counts, jacobians=jacobian.evaluations, jacobian_path=jacobian.path)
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
            self.fail(too_small, "step size underflow: " + FAILURE_CAUSES[reason]
                      + " down to the smallest step this time resolution allows",
                      finite=reason in (NEWTON, ERROR_TEST))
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
        stages = self.solve_stages(h, running)
        failed = running & ~stages.converged
        if bool(failed.any()):
            self.newton_failed(failed, stages, h_abs)

        converged = running & stages.converged
        if not bool(converged.any()):
            return
        z = stages.z
        y_new = self.y + z[:, -1]
        error_norm = self.error_norm(h, y_new, z, converged).to(torch.float64)
        most = self.max_newton_iterations
        safety = 0.9 * (2 * most + 1) / (2 * most + stages.iterations.to(torch.float64))
        factor = self.predicted_factor(h_abs, error_norm)

        reject = converged & (error_norm > 1)
        self.last_failure = torch.where(reject, ERROR_TEST, self.last_failure)
        self.h_abs = torch.where(reject, h_abs * torch.clamp(safety * factor, min=MIN_FACTOR), self.h_abs)
        self.rejected_before |= reject
        self.rejected += reject

        accept = converged & (error_norm <= 1)
        if bool(accept.any()):
            self.accept(accept, h, h_abs, y_new, z, stages, error_norm, safety * factor, lands)

    def newton_failed(self, failed, stages: StageSolution, h_abs):
        """A stale Jacobian is refreshed and the same step retried; with a current one the step is halved."""
        stale = failed & ~self.jacobian_current
        if bool(stale.any()):
            self.refresh_jacobian(stale)
            self.jacobian_current |= stale
        halve = failed & ~stale
        self.h_abs = torch.where(halve, 0.5 * h_abs, self.h_abs)
        self.rejected += halve
        self.rejected_before |= halve
        cause = torch.where(stages.singular, SINGULAR, torch.where(stages.finite, NEWTON, NON_FINITE))
        self.last_failure = torch.where(failed, cause, self.last_failure)
        self.non_finite_failures += failed & (cause == NON_FINITE)
        too_many = self.non_finite_failures > MAX_NON_FINITE_FAILURES
        if bool(too_many.any()):
            self.fail(too_many, f"the stage values came out non-finite (nan or inf) in {MAX_NON_FINITE_FAILURES} "
                                "attempted steps: func returns nan or inf just ahead of the solution")

    def accept(self, accept, h, h_abs, y_new, z, stages: StageSolution, error_norm, factor, lands):
        recompute = accept & (stages.iterations > 2) & (stages.rate > 1e-3)
        factor = torch.clamp(factor, max=MAX_FACTOR)
        # Right after a rejection the step does not grow (RADAU5, and scipy's Radau).
        factor = torch.where(self.rejected_before, torch.clamp(factor, max=1.0), factor)
        factor = torch.where(~recompute & (factor < 1.2), torch.ones_like(factor), factor)
        t_new = self.t + h
        reached = accept & lands
        t_new = torch.where(reached, self.times[self.next_output.clamp(max=len(self.times) - 1)], t_new)
        if self.records is not None:
            self.records.append(StepRecord(t=self.t.clone(), h=torch.where(accept, h, 0.0), y=self.y,
                                           z=torch.where(accept[:, None, None], z, 0.0),
                                           output=torch.where(reached, self.next_output, -1)))
        self.on_accept(accept, h, z)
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
            self.refresh_jacobian(recompute)
        self.jacobian_current = torch.where(accept, recompute, self.jacobian_current) | self.matrix_free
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
        exponent = self.error_exponent
        with_history = ~torch.isnan(self.h_abs_old) & ~torch.isnan(self.error_old) & (error_norm > 0)
        multiplier = torch.where(with_history,
                                 h_abs / self.h_abs_old * (self.error_old / error_norm) ** exponent,
                                 torch.ones_like(h_abs))
        return torch.clamp(multiplier, max=1.0) * error_norm ** -exponent

    def initial_step(self, first_step):
        if first_step is not None:
            return torch.full((self.rows,), float(first_step), dtype=torch.float64, device=self.device)
        # Hairer, Norsett & Wanner's starting step (I, II.4), for the error estimator's order.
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
                         (0.01 / torch.maximum(d1, d2)) ** self.error_exponent)
        return torch.minimum(torch.minimum(100 * h0, h1), torch.full_like(h0, min(interval, self.max_step)))

    def fail(self, rows_failed, cause, budget=False, finite=False):
        row = int(rows_failed.nonzero()[0])
        where = f" (batch row {row}, {int(rows_failed.sum())} of {self.rows} rows failed)" if self.setup.batched else ""
        raise SolverError(self.config.method, float(self.t[row]), cause + where, budget=budget, finite=finite)
