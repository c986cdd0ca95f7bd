"""The adaptive loop that radau5 and the ESDIRK methods share, written once for a batch and for one row.

Each row carries its own time, step size, Jacobian and controller state, and all rows advance
together, one attempted step per iteration. Per attempt and row, a method (a subclass) solves its
stages and estimates the local error; this loop does the rest, as Hairer & Wanner's RADAU5
(Solving ODEs II, IV.8) does it:

- a Newton failure refreshes a stale Jacobian and retries, or halves the step;
- the step size follows the controller (``step_size.py``): Gustafsson's rule, a Newton-dependent
  safety factor, and factors below 1.2 held (keeping the factored Newton matrix);
- steps are clamped so that each requested output time is hit exactly.

The loop is written over row ops (``row_ops.py``), in diffrax's style of one loop that selects
with ``where``: ``TorchOps`` runs a batch of ``(B,)`` tensors, ``FloatOps`` one CPU row on Python
floats (the host path, where each torch op would cost more than its arithmetic). A method's
subclass names its ops and brings the stage kernels for them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..errors import SolverError
from ..validation import check_numeric_options
from .method import ImplicitSetup
from .implicit_function_gradients import StepRecord
from .newton import MAX_ITERATIONS, effective_rtol, newton_tolerance
from .row_ops import TorchOps
from .step_size import ImplicitStepControl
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


@dataclass
class StageSolution:
    """What a method's stage solve gives the loop, per row (in its ops' form: ``(B,)`` tensors, or Python values)."""

    z: torch.Tensor  # (B, s, D) stage increments, or (s, D); the step's result is y + the last (stiffly accurate)
    converged: torch.Tensor  # bool
    iterations: torch.Tensor  # Newton iterations (the most of any stage)
    rate: torch.Tensor  # the last contraction rate (nan if none)
    finite: torch.Tensor  # False where f returned nan/inf
    singular: torch.Tensor  # True where the iteration matrix could not be factored


class AdaptiveImplicitRun:
    """The state of one solve; ``solve`` loops until every row reached the last time.

    Subclasses set ``ops_type`` (``TorchOps`` or ``FloatOps``) and ``error_exponent`` (1 / (order of
    the error estimate + 1)), may set ``max_newton_iterations``, and implement ``solve_stages``,
    ``error_norm`` and ``factorize`` (their Newton matrices' factorization, which
    ``current_factors`` keeps while ``h`` and the Jacobian stay the same) in that ops' form;
    ``on_accept`` lets them keep what they reuse between steps.
    """

    ops_type = TorchOps
    error_exponent: float
    max_newton_iterations = MAX_ITERATIONS  # per stage system

    def __init__(self, setup: ImplicitSetup, t: torch.Tensor, config: SolveConfig, record: bool, tableau):
        check_numeric_options(config.method, config.options, positive=("first_step", "max_step"))
        self.setup, self.config, self.tableau = setup, config, tableau
        self.ops = ops = self.ops_type(setup)
        self.field = setup.field
        self.rows, self.dim = setup.rows.shape
        self.dtype, self.device = setup.rows.dtype, setup.rows.device
        self.times = ops.times(t)
        first, last = float(t[0]), float(t[-1])
        self.direction = 1.0 if last > first else -1.0
        self.interval = abs(last - first)
        self.rtol, self.atol = effective_rtol(config.rtol, self.dtype), config.atol
        self.tol = newton_tolerance(config.rtol, self.dtype)
        self.max_step = float(config.options.get("max_step", math.inf))
        self.max_steps = config.options.get("max_steps", DEFAULT_MAX_STEPS)
        self.control = ImplicitStepControl(ops, self.error_exponent, self.max_newton_iterations)

        self.t = ops.full(first)
        self.y = y = ops.initial_state(setup.rows)
        self.f = self.evaluate(self.t, y)
        if not ops.all_finite(self.f):
            raise SolverError(config.method, first, "func returned nan or inf at the initial state")
        # With options["jvp"] there is no Jacobian to keep: products are taken where they are needed.
        self.matrix_free = setup.jacobian.matrix_free
        self._current_factors = None  # (h, factorize(h)) of the last factorization
        self.nfe = ops.full(1 if self.matrix_free else 2, torch.long)
        self.jacobian = None if self.matrix_free else self.new_jacobian(self.t, y)  # +1 above: its pass
        self.jacobian_current = ops.full(True, torch.bool)  # at this step's start
        first_step = config.options.get("first_step")
        if first_step is not None:
            self.h_abs = ops.full(float(first_step))
        else:
            self.h_abs = self.control.initial_step(self.evaluate, self.t, y, self.f, self.direction, self.interval,
                                                   self.max_step, self.atol, self.rtol)
            self.nfe += 1
        self.rejected_before = ops.full(False, torch.bool)
        # Why each row's last attempt failed, for the message if the step size underflows.
        self.last_failure = ops.full(NEWTON, torch.long)
        self.non_finite_failures = ops.full(0, torch.long)
        self.next_output = ops.full(1, torch.long)
        self.outputs = [y] + [ops.zeros_like(y) for _ in range(len(self.times) - 1)]
        self.steps = ops.full(0, torch.long)
        self.rejected = ops.full(0, torch.long)
        # Accepted steps, kept only when a gradient will be taken (see implicit_function_gradients.py).
        self.records: list[StepRecord] | None = [] if record else None

    def evaluate(self, t, y):
        return self.ops.evaluate(t, y)

    def refresh_jacobian(self, rows):
        """A fresh Jacobian at the current state of ``rows`` (one evaluation each)."""
        if self.matrix_free:
            return
        self.jacobian = self.ops.rows_where(rows, self.new_jacobian(self.t, self.y), self.jacobian)
        self.nfe += rows

    def new_jacobian(self, t, y):
        """A fresh Jacobian; where a row takes it is the caller's business (it costs one evaluation there)."""
        jacobian = self.ops.jacobian(t, y)
        self._current_factors = None  # factors made from the old Jacobian are stale
        return jacobian

    def current_factors(self, h):
        """``factorize(h)``, made again only when ``h`` or the Jacobian changed."""
        if self._current_factors is not None and _same(self._current_factors[0], h):
            return self._current_factors[1]
        factors = self.factorize(h)
        self._current_factors = (h, factors)
        return factors

    # -- what a method provides --------------------------------------------------------------

    def solve_stages(self, h, running) -> StageSolution:
        raise NotImplementedError

    def error_norm(self, h, y_new, z, converged):
        raise NotImplementedError

    def on_accept(self, accept, h, z):
        """Called with the accepted rows before the state moves on."""

    def factorize(self, h):
        raise NotImplementedError

    # -- the loop ----------------------------------------------------------------------------

    def solve(self):
        with self.ops.errors_ignored():
            attempts = 0
            while True:
                running = self.next_output < len(self.times)
                if not self.ops.any(running):
                    break
                attempts += 1
                if attempts > self.max_steps:
                    self.fail(running, f"step budget exhausted: {self.max_steps} attempted steps; "
                                       "raise options['max_steps']", budget=True)
                self.attempt(running)
        jacobian, counts = self.setup.jacobian, self.ops.counts
        stats = ImplicitStats(nfe=counts(self.nfe), steps=counts(self.steps), rejected=counts(self.rejected),
                              jacobians=jacobian.evaluations, jacobian_path=jacobian.path)
        return self.ops.stack_outputs(self.outputs), self.records, stats

    def attempt(self, running):
        ops = self.ops
        target = ops.output_time(self.times, self.next_output)
        too_small = running & ops.not_(self.h_abs >= ops.min_step(self.t, self.direction))  # nan counts as too small
        if ops.any(too_small):
            row = ops.first(too_small)
            if math.isnan(ops.at(self.h_abs, row)):
                self.fail(too_small, "the step size became nan: func returned non-finite values near this time")
            reason = int(ops.at(self.last_failure, row))
            self.fail(too_small, "step size underflow: " + FAILURE_CAUSES[reason]
                      + " down to the smallest step this time resolution allows",
                      finite=reason in (NEWTON, ERROR_TEST))
        if self.max_step < math.inf:
            limited = self.h_abs > self.max_step
            self.h_abs = ops.where(limited, self.max_step, self.h_abs)
            self.control.forget(limited)

        # A step that would end within 1e-4 of itself short of the next output time (or
        # beyond it) is stretched or cut to end exactly there, as RADAU5 does at the end of
        # the interval: a sliver step of a few ulps would follow otherwise.
        lands = self.direction * (self.t + 1.0001 * self.direction * self.h_abs - target) >= 0
        t_new = ops.where(lands, target, self.t + self.direction * self.h_abs)
        h = ops.where(running, t_new - self.t, 0.0)
        h_abs = ops.abs(h)
        stages = self.solve_stages(h, running)
        failed = running & ops.not_(stages.converged)
        if ops.any(failed):
            self.newton_failed(failed, stages, h_abs)

        converged = running & stages.converged
        if not ops.any(converged):
            return
        z = stages.z
        y_new = self.y + ops.last_stage(z)
        error_norm = ops.as_float64(self.error_norm(h, y_new, z, converged))
        factor = self.control.proposed_factor(h_abs, error_norm, stages.iterations)

        reject = converged & (error_norm > 1)
        self.last_failure = ops.where(reject, ERROR_TEST, self.last_failure)
        self.h_abs = ops.where(reject, self.control.after_rejection(h_abs, factor), self.h_abs)
        self.rejected_before |= reject
        self.rejected += reject

        accept = converged & (error_norm <= 1)  # (a nan norm is neither: the row tries again)
        if ops.any(accept):
            self.accept(accept, h, h_abs, y_new, z, stages, error_norm, factor, lands)

    def newton_failed(self, failed, stages: StageSolution, h_abs):
        """A stale Jacobian is refreshed and the same step retried; with a current one the step is halved."""
        ops = self.ops
        stale = failed & ops.not_(self.jacobian_current)
        if ops.any(stale):
            self.refresh_jacobian(stale)
            self.jacobian_current |= stale
        halve = failed & ops.not_(stale)
        self.h_abs = ops.where(halve, 0.5 * h_abs, self.h_abs)
        self.rejected += halve
        self.rejected_before |= halve
        cause = ops.where(stages.singular, SINGULAR, ops.where(stages.finite, NEWTON, NON_FINITE))
        self.last_failure = ops.where(failed, cause, self.last_failure)
        self.non_finite_failures += failed & (cause == NON_FINITE)
        too_many = self.non_finite_failures > MAX_NON_FINITE_FAILURES
        if ops.any(too_many):
            self.fail(too_many, f"the stage values came out non-finite (nan or inf) in {MAX_NON_FINITE_FAILURES} "
                                "attempted steps: func returns nan or inf just ahead of the solution")

    def accept(self, accept, h, h_abs, y_new, z, stages: StageSolution, error_norm, factor, lands):
        ops = self.ops
        recompute = accept & (stages.iterations > 2) & (stages.rate > 1e-3)
        factor = self.control.accepted_factor(factor, self.rejected_before, recompute)
        reached = accept & lands
        t_new = ops.where(reached, ops.output_time(self.times, self.next_output), self.t + h)
        if self.records is not None:
            record = ops.as_record
            self.records.append(StepRecord(t=record(self.t), h=record(ops.where(accept, h, 0.0)), y=record(self.y),
                                           z=record(ops.rows_where(accept, z, 0.0)),
                                           output=record(ops.where(reached, self.next_output, -1))))
        self.on_accept(accept, h, z)
        self.control.remember(accept, h_abs, error_norm)
        # A step cut short to land on an output says little about the step size the
        # solution allows: the next step starts from the uncut proposal if that is larger.
        next_h = h_abs * factor
        next_h = ops.where(reached & (h_abs < self.h_abs), ops.maximum(next_h, self.h_abs), next_h)
        self.h_abs = ops.where(accept, next_h, self.h_abs)
        self.t = ops.where(accept, t_new, self.t)
        self.y = ops.rows_where(accept, y_new, self.y)
        self.f = ops.rows_where(accept, self.evaluate(self.t, self.y), self.f)
        self.nfe += accept
        if ops.any(recompute):
            self.refresh_jacobian(recompute)
        self.jacobian_current = ops.where(accept, recompute, self.jacobian_current) | self.matrix_free
        self.rejected_before &= ops.not_(accept)
        self.steps += accept
        if ops.any(reached):
            ops.store_outputs(self.outputs, reached, self.next_output, self.y)
            self.next_output += reached

    def fail(self, rows_failed, cause, budget=False, finite=False):
        row = self.ops.first(rows_failed)
        where = (f" (batch row {row}, {self.ops.count(rows_failed)} of {self.rows} rows failed)"
                 if self.setup.batched else "")
        raise SolverError(self.config.method, float(self.ops.at(self.t, row)), cause + where, budget=budget,
                          finite=finite)


def _same(a, b) -> bool:
    """Whether two steps are equal: ``(B,)`` tensors element for element, or floats."""
    return torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b
