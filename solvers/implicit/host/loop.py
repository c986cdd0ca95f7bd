"""The adaptive loop of ``adaptive.py`` for one row, in Python floats: the host path's controller.

Each test and update is the batched loop's, in the same order, with the row masks gone: a
Newton failure refreshes a stale Jacobian or halves the step, Gustafsson's predictive controller
with the Newton-dependent safety factor, the factored matrix kept for factors below 1.2, steps
landing on the output times. Where the batched loop relies on tensor semantics (``nan``
propagating through ``clamp``/``minimum``, ``0 ** -x = inf``) the helpers below say so. Keep the
two in step: tests/test_stiff_host.py compares them count for count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ...errors import SolverError
from ...registry import SolveConfig
from ...stats import ImplicitStats
from ..adaptive import (DEFAULT_MAX_STEPS, ERROR_TEST, FAILURE_CAUSES, MAX_FACTOR, MAX_NON_FINITE_FAILURES,
                        MIN_FACTOR, NEWTON, NON_FINITE, SINGULAR)
from ..method import ImplicitSetup
from ..newton import MAX_ITERATIONS, effective_rtol, newton_tolerance
from ..implicit_function_gradients import StepRecord
from .problem import HostProblem


def nan_min(a: float, b: float) -> float:
    """``min`` that returns nan when either is nan, as ``torch.minimum`` and ``clamp(max=)`` do."""
    return math.nan if a != a or b != b else min(a, b)


def nan_max(a: float, b: float) -> float:
    return math.nan if a != a or b != b else max(a, b)


def power(base: float, exponent: float) -> float:
    """``base ** exponent`` as torch computes it for ``base >= 0``: ``0 ** -x`` is inf, not an error."""
    return math.inf if base == 0 and exponent < 0 else base ** exponent


def scalar_over(numerator: float, denominator: float) -> float:
    """``numerator / denominator`` as torch rounds a Python scalar over a tensor: times the reciprocal."""
    return numerator * (1.0 / denominator)


def error_scale(atol: float, rtol: float, magnitude: np.ndarray) -> np.ndarray:
    """``newton.error_scale`` on NumPy: ``atol + rtol |y|``, kept positive."""
    return np.maximum(atol + rtol * magnitude, np.finfo(magnitude.dtype).tiny)


def rms(x: np.ndarray) -> float:
    """Root-mean-square of all components (``newton.rms`` of one row)."""
    flat = x.reshape(-1)
    return float(np.sqrt(np.dot(flat, flat)) / math.sqrt(flat.size))


@dataclass
class HostStages:
    """``adaptive.StageSolution`` for one row."""

    z: np.ndarray  # (s, D) stage increments; the step's result is y + z[-1]
    converged: bool
    iterations: int
    rate: float
    finite: bool
    singular: bool


def serves(setup: ImplicitSetup, config: SolveConfig) -> bool:
    """Whether the host path takes this solve: one row, on the CPU, in float32/float64, with a Jacobian
    matrix (``options["jvp"]`` solves by GMRES on torch), at scalar tolerances."""
    rows = setup.rows
    return (rows.shape[0] == 1 and rows.device.type == "cpu" and rows.dtype in (torch.float32, torch.float64)
            and not setup.jacobian.matrix_free
            and not isinstance(config.rtol, torch.Tensor) and not isinstance(config.atol, torch.Tensor))


class HostAdaptiveRun:
    """One row's solve; subclasses provide what ``AdaptiveImplicitRun``'s subclasses do, on NumPy."""

    error_exponent: float
    max_newton_iterations = MAX_ITERATIONS

    def __init__(self, setup: ImplicitSetup, t: torch.Tensor, config: SolveConfig, record: bool):
        self.setup, self.config = setup, config
        self.problem = HostProblem(setup)
        y = setup.rows.detach()[0].numpy().copy()
        self.dim, self.dtype = y.shape[0], y.dtype
        self.times = t.detach().to(torch.float64).tolist()
        self.direction = 1.0 if self.times[-1] > self.times[0] else -1.0
        self.rtol, self.atol = effective_rtol(config.rtol, setup.rows.dtype), float(config.atol)
        self.tol = newton_tolerance(config.rtol, setup.rows.dtype)
        self.max_step = float(config.options.get("max_step", math.inf))
        self.max_steps = config.options.get("max_steps", DEFAULT_MAX_STEPS)
        self.identity = np.eye(self.dim, dtype=self.dtype)

        self.t, self.y = self.times[0], y
        self.f = self.evaluate(self.t, y)
        if not np.isfinite(self.f).all():
            raise SolverError(config.method, self.times[0], "func returned nan or inf at the initial state")
        self._current_factors = None  # (h, factorize(h)) of the last factorization
        self.nfe = 2
        self.jacobian = self.new_jacobian(self.t, y)  # +1 above: its pass
        self.jacobian_current = True
        self.h_abs = self.initial_step(config.options.get("first_step"))
        self.h_abs_old = self.error_old = math.nan
        self.rejected_before = False
        self.last_failure = NEWTON
        self.non_finite_failures = 0
        self.next_output = 1
        self.outputs = [y] + [np.zeros_like(y) for _ in range(len(self.times) - 1)]
        self.steps = self.rejected = 0
        self.records: list[StepRecord] | None = [] if record else None

    def evaluate(self, t: float, y: np.ndarray) -> np.ndarray:
        return self.problem(t, y)

    def real(self, value: float):
        """``value`` in the state's dtype (the batched loop's ``h.to(dtype)``)."""
        return self.dtype.type(value)

    def new_jacobian(self, t, y):
        jacobian = self.problem.jacobian(t, y)
        self._current_factors = None
        return jacobian

    def refresh_jacobian(self):
        self.jacobian = self.new_jacobian(self.t, self.y)
        self.nfe += 1

    def current_factors(self, h: float):
        if self._current_factors is not None and self._current_factors[0] == h:
            return self._current_factors[1]
        factors = self.factorize(h)
        self._current_factors = (h, factors)
        return factors

    # -- what a method provides --------------------------------------------------------------

    def solve_stages(self, h: float) -> HostStages:
        raise NotImplementedError

    def error_norm(self, h: float, y_new: np.ndarray, z: np.ndarray) -> float:
        raise NotImplementedError

    def on_accept(self, h: float, z: np.ndarray):
        """Called with an accepted step before the state moves on."""

    def factorize(self, h: float):
        raise NotImplementedError

    # -- the loop ----------------------------------------------------------------------------

    def solve(self):
        with np.errstate(all="ignore"):  # nan and inf are found and reported by the tests, as on torch
            return self._solve()

    def _solve(self):
        attempts = 0
        while self.next_output < len(self.times):
            attempts += 1
            if attempts > self.max_steps:
                self.fail(f"step budget exhausted: {self.max_steps} attempted steps; raise options['max_steps']",
                          budget=True)
            self.attempt()
        jacobian = self.setup.jacobian
        counts = dict(nfe=self.nfe, steps=self.steps, rejected=self.rejected)
        counts = {key: torch.tensor([value] if self.setup.batched else value) for key, value in counts.items()}
        stats = ImplicitStats(**counts, jacobians=jacobian.evaluations, jacobian_path=jacobian.path)
        outputs = torch.from_numpy(np.stack(self.outputs))[:, None, :]
        return outputs, self.records, stats

    def attempt(self):
        target = self.times[self.next_output]
        min_step = 10 * abs(math.nextafter(self.t, self.direction * math.inf) - self.t)
        if not self.h_abs >= min_step:  # a nan step size counts as too small
            if math.isnan(self.h_abs):
                self.fail("the step size became nan: func returned non-finite values near this time")
            reason = self.last_failure
            self.fail("step size underflow: " + FAILURE_CAUSES[reason]
                      + " down to the smallest step this time resolution allows", finite=reason in (NEWTON, ERROR_TEST))
        if self.h_abs > self.max_step:  # limits on the step reset the controller's memory, as in RADAU5
            self.h_abs, self.h_abs_old, self.error_old = self.max_step, math.nan, math.nan

        # Landing on the next output time: see AdaptiveImplicitRun.attempt.
        lands = self.direction * (self.t + 1.0001 * self.direction * self.h_abs - target) >= 0
        t_new = target if lands else self.t + self.direction * self.h_abs
        h = t_new - self.t
        h_abs = abs(h)
        stages = self.solve_stages(h)
        if not stages.converged:
            self.newton_failed(stages, h_abs)
            return
        z = stages.z
        y_new = self.y + z[-1]
        error_norm = float(self.error_norm(h, y_new, z))
        most = self.max_newton_iterations
        safety = scalar_over(0.9 * (2 * most + 1), 2 * most + stages.iterations)
        factor = self.predicted_factor(h_abs, error_norm)
        if error_norm > 1:
            self.last_failure = ERROR_TEST
            self.h_abs = h_abs * nan_max(safety * factor, MIN_FACTOR)
            self.rejected_before = True
            self.rejected += 1
        elif error_norm <= 1:  # (a nan norm is neither: the batched loop tries again)
            self.accept(h, h_abs, y_new, z, stages, error_norm, safety * factor, lands)

    def newton_failed(self, stages: HostStages, h_abs: float):
        if not self.jacobian_current:  # a stale Jacobian is refreshed and the same step retried
            self.refresh_jacobian()
            self.jacobian_current = True
        else:  # with a current one the step is halved
            self.h_abs = 0.5 * h_abs
            self.rejected += 1
            self.rejected_before = True
        cause = SINGULAR if stages.singular else NEWTON if stages.finite else NON_FINITE
        self.last_failure = cause
        self.non_finite_failures += cause == NON_FINITE
        if self.non_finite_failures > MAX_NON_FINITE_FAILURES:
            self.fail(f"the stage values came out non-finite (nan or inf) in {MAX_NON_FINITE_FAILURES} "
                      "attempted steps: func returns nan or inf just ahead of the solution")

    def accept(self, h, h_abs, y_new, z, stages: HostStages, error_norm, factor, lands):
        recompute = stages.iterations > 2 and stages.rate > 1e-3
        factor = nan_min(factor, MAX_FACTOR)
        if self.rejected_before:  # right after a rejection the step does not grow
            factor = nan_min(factor, 1.0)
        if not recompute and factor < 1.2:
            factor = 1.0
        t_new = self.times[self.next_output] if lands else self.t + h
        if self.records is not None:
            self.records.append(StepRecord(
                t=torch.tensor([self.t], dtype=torch.float64), h=torch.tensor([h], dtype=torch.float64),
                y=torch.from_numpy(self.y)[None], z=torch.from_numpy(z)[None],
                output=torch.tensor([self.next_output if lands else -1])))
        self.on_accept(h, z)
        self.h_abs_old, self.error_old = h_abs, error_norm
        next_h = h_abs * factor
        if lands and h_abs < self.h_abs:  # a step cut short to land: start again from the uncut proposal
            next_h = nan_max(next_h, self.h_abs)
        self.h_abs = next_h
        self.t, self.y = t_new, y_new
        self.f = self.evaluate(self.t, self.y)
        self.nfe += 1
        if recompute:
            self.refresh_jacobian()
        self.jacobian_current = recompute
        self.rejected_before = False
        self.steps += 1
        if lands:
            self.outputs[self.next_output] = self.y
            self.next_output += 1

    # -- pieces ------------------------------------------------------------------------------

    def predicted_factor(self, h_abs: float, error_norm: float) -> float:
        """Gustafsson's predictive controller (one-step form until there is a history)."""
        exponent = self.error_exponent
        if not math.isnan(self.h_abs_old) and not math.isnan(self.error_old) and error_norm > 0:
            multiplier = h_abs / self.h_abs_old * power(self.error_old / error_norm, exponent)
        else:
            multiplier = 1.0
        return nan_min(multiplier, 1.0) * power(error_norm, -exponent)

    def initial_step(self, first_step) -> float:
        if first_step is not None:
            return float(first_step)
        interval = abs(self.times[-1] - self.times[0])
        scale = error_scale(self.atol, self.rtol, np.abs(self.y))
        d0, d1 = rms(self.y / scale), rms(self.f / scale)
        h0 = nan_min(1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01 * d0 / d1, interval)
        y1 = self.y + self.real(self.direction * h0) * self.f
        f1 = self.evaluate(self.t + self.direction * h0, y1)
        self.nfe += 1
        d2 = rms((f1 - self.f) / scale) / h0
        if d1 <= 1e-15 and d2 <= 1e-15:
            h1 = max(h0 * 1e-3, 1e-6)
        else:
            h1 = power(scalar_over(0.01, nan_max(d1, d2)), self.error_exponent)
        return nan_min(nan_min(100 * h0, h1), min(interval, self.max_step))

    def fail(self, cause, budget=False, finite=False):
        where = " (batch row 0, 1 of 1 rows failed)" if self.setup.batched else ""
        raise SolverError(self.config.method, self.t, cause + where, budget=budget, finite=finite)
