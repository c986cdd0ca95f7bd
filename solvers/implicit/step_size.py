"""The step-size controller of the adaptive implicit methods, apart from the loop that takes the steps.

As Hairer & Wanner's RADAU5 (Solving ODEs II, IV.8) controls the step, written over row ops
(``row_ops.py``) so that one controller serves a batch and the host path's single row; the split
from the loop is diffrax's (``solver.step``, then ``stepsize_controller.adapt_step_size``):

- Gustafsson's predictive rule, in its one-step form until there is a history;
- a safety factor that shrinks with the Newton iterations the step took;
- after an accepted step: at most 10x, no growth right after a rejection, and factors below
  1.2 held at 1 (keeping the factored Newton matrix) unless the Jacobian is refreshed;
- after a rejected one: at least 0.2x;
- Hairer, Norsett & Wanner's starting step (I, II.4), for the error estimator's order.
"""

from __future__ import annotations

import math

MIN_FACTOR, MAX_FACTOR = 0.2, 10.0
HOLD_BELOW = 1.2  # factors below this keep the step (and its factorization) as it is


class ImplicitStepControl:
    """Per row: the last accepted step and its error norm (nan: no history), and the rules above."""

    def __init__(self, ops, error_exponent: float, max_newton_iterations: int):
        self.ops = ops
        self.error_exponent = error_exponent
        self.max_newton_iterations = max_newton_iterations
        self.h_abs_old = ops.full(math.nan)
        self.error_old = ops.full(math.nan)

    def forget(self, rows):
        """A limit on the step resets the memory of ``rows``, as in RADAU5."""
        self.h_abs_old = self.ops.where(rows, math.nan, self.h_abs_old)
        self.error_old = self.ops.where(rows, math.nan, self.error_old)

    def remember(self, accepted, h_abs, error_norm):
        self.h_abs_old = self.ops.where(accepted, h_abs, self.h_abs_old)
        self.error_old = self.ops.where(accepted, error_norm, self.error_old)

    def proposed_factor(self, h_abs, error_norm, newton_iterations):
        """The safety factor times Gustafsson's prediction for the next step of the one just tried."""
        ops, exponent, most = self.ops, self.error_exponent, self.max_newton_iterations
        safety = ops.scalar_over(0.9 * (2 * most + 1), 2 * most + ops.as_float64(newton_iterations))
        with_history = (ops.not_(ops.isnan(self.h_abs_old)) & ops.not_(ops.isnan(self.error_old))
                        & (error_norm > 0))
        multiplier = ops.where(with_history, ops.divide(h_abs, self.h_abs_old)
                               * ops.power(ops.divide(self.error_old, error_norm), exponent), 1.0)
        return safety * (ops.clamp_max(multiplier, 1.0) * ops.power(error_norm, -exponent))

    def after_rejection(self, h_abs, factor):
        return h_abs * self.ops.clamp_min(factor, MIN_FACTOR)

    def accepted_factor(self, factor, rejected_before, jacobian_refreshed):
        """``factor`` capped, not above 1 right after a rejection (RADAU5, and scipy's Radau), and held at 1
        below ``HOLD_BELOW`` unless the Jacobian is refreshed anyway."""
        ops = self.ops
        factor = ops.clamp_max(factor, MAX_FACTOR)
        factor = ops.where(rejected_before, ops.clamp_max(factor, 1.0), factor)
        return ops.where(ops.not_(jacobian_refreshed) & (factor < HOLD_BELOW), 1.0, factor)

    def initial_step(self, evaluate, t, y, f, direction, interval, max_step, atol, rtol):
        """``h_abs`` per row, from one evaluation of ``f`` (``evaluate(t, y)``) a trial step ahead."""
        ops = self.ops
        scale = ops.error_scale(atol, rtol, ops.magnitude(y))
        d0, d1 = ops.rms(y / scale), ops.rms(f / scale)
        h0 = ops.clamp_max(ops.where((d0 < 1e-5) | (d1 < 1e-5), 1e-6, ops.divide(0.01 * d0, d1)), interval)
        y1 = y + ops.per_row(direction * h0) * f
        f1 = evaluate(t + direction * h0, y1)
        d2 = ops.divide(ops.rms((f1 - f) / scale), h0)
        small = (d1 <= 1e-15) & (d2 <= 1e-15)
        h1 = ops.where(small, ops.clamp_min(h0 * 1e-3, 1e-6),
                       ops.power(ops.scalar_over(0.01, ops.maximum(d1, d2)), self.error_exponent))
        return ops.clamp_max(ops.minimum(100 * h0, h1), min(interval, max_step))
