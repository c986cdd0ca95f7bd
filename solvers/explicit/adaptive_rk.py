"""The in-house adaptive explicit Runge-Kutta stepper: any FSAL embedded pair (``embedded_tableaux``),
torchdiffeq's step-size control (``step_control``), dense output at the requested times.

One step, with ``h`` signed (negative for a decreasing solve) and ``t_i = t0 + c_i h``::

    k_0 = f(t0, y0)  (the last step's last stage: FSAL)
    k_i = f(t_i, y0 + h sum_j a_ij k_j)                 i = 1 .. s-1; the last input is y1
    err = h sum_i e_i k_i,  ratio = norm(err / (atol + rtol max(|y0|, |y1|)))

The step is accepted when ``ratio <= 1``; the outputs it covers are interpolated (``y1`` itself at its
end, for the pairs whose interpolant is not torchdiffeq's). Stages at ``c_i = 1`` are evaluated one
float below the step's end (toward its start), as torchdiffeq does, so that a field with a jump there
sees the side the step came from.

For ``node_rl.odeint`` in float32 the sums are formed with torchdiffeq 0.2.5's rounding (``stage_sums``:
each weight and ``h`` rounded to float32, each product rounded, the terms added in ``torch.sum``'s order
over torchdiffeq's stacked stages), and dopri5's interpolant is fitted and evaluated as torchdiffeq's
(``interp._interp_fit``, ``_interp_evaluate``): at tight tolerances the error estimate is mostly rounding,
and then every step, and every output, is torchdiffeq's to the bit. float64, and ``solve``, keep the
faster fused adds (``AdaptiveRK.stage_sums`` says why).

Written here, not handed to torchdiffeq (the same rules), for speed: times on floats, one sync per step,
an interpolant only where an output falls (docs/solvers.md, "Coming from torchdiffeq", says what
torchdiffeq's step costs instead).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import SolverError
from ..fields_with_autograd import first_evaluation
from ..stats import SolveStats
from ..validation import all_finite, check_derivative
from .embedded_tableaux import EmbeddedTableau
from .stage_sums import CHAINED_FROM, FusedSums, in_dtype, torchdiffeq_sums
from .step_control import StepControl

STIFF_HINT = "if the problem is stiff, an implicit method (radau5, kvaerno5, scipy:BDF) needs far fewer steps"


class AdaptiveRK:
    """Integrates with an FSAL embedded pair, torchdiffeq's controller and its dense output.

    ``torchdiffeq_rounding``: form float32 stage sums as torchdiffeq does (``stage_sums``), for the drop-in
    ``node_rl.odeint``, whose float32 steps must be torchdiffeq's; ``solve`` keeps the fused adds, its own API's
    faster arithmetic (``stage_sums`` says what the rounding costs)."""

    def __init__(self, pair: EmbeddedTableau, *, torchdiffeq_rounding: bool = False):
        self.pair = pair
        self.torchdiffeq_rounding = torchdiffeq_rounding
        self.order = pair.order
        self.stages = pair.stages
        tableau = pair.tableau
        self._nodes = tuple(float(c) for c in tableau.c)
        self._stage_terms = [_terms(row) for row in tableau.a[1:]]  # row 0 is empty: k_0 is f(t0, y0)
        self._error_terms = _terms(pair.error)
        # Per stage with a non-zero interpolant: (stage, coefficients of theta**1 .. theta**P).
        self._dense = [(i, tuple(float(w) for w in row)) for i, row in enumerate(pair.dense) if any(row)]
        # The weights of every sum a step forms (``stage_sums``): a_1 .. a_{s-1} (a_i has i weights, zeros included,
        # as torchdiffeq's beta), the error's, and the midpoint of torchdiffeq's quartic where the pair has one.
        self._rows = [tuple(float(w) for w in row) for row in tableau.a[1:]] + [tuple(float(e) for e in pair.error)]
        self._quartic = pair.midpoint is not None
        if self._quartic:
            self._rows.append(tuple(float(m) for m in pair.midpoint))
        # Per (dtype, device, whether the chained adds serve: a state of CHAINED_FROM entries or more).
        self._stage_sums: dict = {}

    def solve(self, func, y0: torch.Tensor, times: list, control: StepControl, *, keep_outputs: bool = True,
              method: str = "") -> tuple[list, SolveStats]:
        """``y`` at every time in ``times`` (floats, strictly monotonic), or only at the last one.

        Returns the list of states and the statistics. Raises SolverError for a step-size
        underflow, a non-finite state or an exhausted budget.
        """
        dtype, device = y0.dtype, y0.device
        if len(times) < 2:
            return [y0], SolveStats(nfe=0, steps=0, rejected=0)
        direction = 1.0 if times[-1] > times[0] else -1.0
        clock = _Clock(dtype, self._nodes[1:])
        sums = self.stage_sums(dtype, device, y0.numel())
        t0 = times[0]
        start = torch.tensor(t0, dtype=dtype, device=device)
        # Decides, for a graph-free solve, whether func differentiates inside (fields_with_autograd).
        func, f0 = first_evaluation(func, start, y0, method)
        check_derivative(f0, y0, method)
        if not all_finite(f0):
            raise SolverError(method, t0, "the derivative at the initial state is nan or inf")
        nfe = 1
        if control.first_step is None:
            dt = control.initial_step(func, t0, y0, f0, self.order, direction)
            nfe += 1
        else:
            dt = control.first_step
        outputs = [y0] if keep_outputs else []
        y, index, attempts, accepted, rejected = y0, 1, 0, 0, 0
        last = len(times)
        while index < last:
            dt = control.clamp(dt)
            if attempts >= control.max_num_steps:
                raise SolverError(method, t0, f"step budget exhausted: {control.max_num_steps} attempted steps "
                                  f"toward the output at t={times[index]:.10g}; raise options['max_num_steps'], "
                                  f"or {STIFF_HINT}", budget=True)
            h = direction * dt
            t1 = t0 + h
            if t1 == t0:
                raise SolverError(method, t0, f"step size underflow (dt={dt:.3g}); {STIFF_HINT}", finite=True)
            k, y1, weights = self._stages(func, y, f0, h, clock.stage_times(t0, h, t1), sums)
            ratio = self._error_ratio(k, weights, y, y1, control, sums)
            attempts += 1
            if math.isnan(ratio):
                raise _non_finite(method, t0, t1)
            if ratio <= 1 or dt <= control.min_step:
                accepted += 1
                # An overflowing state can pass the error test (inf / inf scale = nan, but a derivative that does
                # not depend on y gives a zero error): one check per step that holds an output catches it.
                if (times[index] - t1) * direction <= 0 and not all_finite(y1):
                    raise _non_finite(method, t0, t1)
                interpolant = None
                while index < last and (times[index] - t1) * direction <= 0:
                    if keep_outputs or index == last - 1:
                        at = times[index]
                        if interpolant is None:
                            interpolant = self._interpolant(y, y1, k, weights, h, sums)
                        if at == t1 and interpolant is None:
                            outputs.append(y1)
                        else:  # torchdiffeq evaluates its quartic at the step's end too
                            outputs.append(self._dense_output(y, k, interpolant, h, t0, t1, at))
                    index += 1
                    attempts = 0
                y, f0, t0 = y1, k[-1], t1
            else:
                rejected += 1
            dt = control.next_step(dt, ratio, self.order)
        nfe += (accepted + rejected) * (self.stages - 1)
        return outputs, SolveStats(nfe=nfe, steps=accepted, rejected=rejected)

    def stage_sums(self, dtype: torch.dtype, device: torch.device, numel: int):
        """How this pair's stage sums are formed for a state of ``numel`` entries of ``dtype`` on ``device``
        (``stage_sums``).

        float32 with ``torchdiffeq_rounding`` takes torchdiffeq's rounding: at tight tolerances it decides the
        steps. Everything else keeps the fused adds, one operation per non-zero weight, whose rounding moves
        float64 times by some 1e-11 and no evaluation. On the spiral bench (float32, a 1x2 state, where each
        operation's overhead is the cost) torchdiffeq's rounding made the drop-in's backprop training about 25%
        slower (torchdiffeq / ours 2.32-2.44 before, 1.88-1.90 with it: docs/solvers.md, "Coming from
        torchdiffeq"), a cost ``solve`` does not pay.
        """
        exact = self.torchdiffeq_rounding and dtype == torch.float32
        key = (dtype, device, exact and numel >= CHAINED_FROM)
        if key not in self._stage_sums:
            sums = torchdiffeq_sums(self._rows, dtype, device, numel) if exact else FusedSums(self._rows)
            self._stage_sums[key] = sums
        return self._stage_sums[key]

    def _stages(self, func, y, f0, h: float, stage_times: list, sums) -> tuple:
        """``(k, y1, weights)``: the stages ``[k_0, ..., k_{s-1}]`` of one step, its result and the step's weights."""
        weights = sums.weights(h)
        times = torch.tensor(stage_times, dtype=y.dtype, device=y.device).unbind(0)
        k = [f0]
        for row, time in enumerate(times):
            y_stage = sums.stage(y, k, row, weights)
            k.append(func(time, y_stage))
        return k, y_stage, weights

    def _error_ratio(self, k: list, weights, y0, y1, control: StepControl, sums) -> float:
        with torch.no_grad():  # the controller's input only: no graph
            return control.error_ratio(sums.total(k, self.stages - 1, weights), y0, y1)

    def _interpolant(self, y0, y1, k: list, weights, h: float, sums):
        """What the outputs inside the step just accepted are evaluated from: torchdiffeq's quartic, fitted as it
        fits it, where the sums are torchdiffeq's (``_dense_output`` otherwise takes the stage weights)."""
        if self._quartic and sums.torchdiffeq_bits:
            y_mid = sums.total(k, self.stages, weights).add_(y0)
            return _quartic_fit(y0, y1, y_mid, k[0], k[-1], float(in_dtype(y0.dtype, h)))
        return None

    def _dense_output(self, y0, k: list, interpolant, h: float, t0: float, t1: float, at: float) -> torch.Tensor:
        """The state at ``at`` inside the step from ``t0`` to ``t1``: torchdiffeq's quartic as it evaluates it, or
        ``y0 + h sum_i w_i(theta) k_i``."""
        if interpolant is not None:
            return _quartic_at(interpolant, in_dtype(y0.dtype, (at - t0) / (t1 - t0)))
        theta = (at - t0) / h
        out = y0
        for i, powers in self._dense:
            weight, power = 0.0, 1.0
            for coef in powers:
                power *= theta
                weight += coef * power
            out = out.add(k[i], alpha=h * weight) if out is y0 else out.add_(k[i], alpha=h * weight)
        return out


def _quartic_fit(y0, y1, y_mid, f0, f1, dt: float) -> list:
    """torchdiffeq 0.2.5's ``_interp_fit``, rounded where it rounds (``dt`` is a float of the state's dtype):
    ``[e, d, c, b, a]`` of ``a x^4 + b x^3 + c x^2 + d x + e`` on ``x`` in ``[0, 1]``, from::

        a = 2 dt (f1 - f0) - 8 (y1 + y0) + 16 y_mid
        b = dt (5 f0 - 3 f1) + 18 y0 + 14 y1 - 32 y_mid
        c = dt (f1 - 4 f0) - 11 y0 - 5 y1 + 16 y_mid,   d = dt f0,   e = y0

    each product and sum rounded once, in that order. A product by a power of two is exact, so it rides an
    ``add``'s ``alpha`` (``x - 8 s`` rounds once whether or not the add is fused), and ``5 f0`` is ``f0 + 4 f0``
    rounded once: the same bits in fewer operations than the expression as written."""
    a = torch.sub(f1, f0).mul_(2 * dt).sub_(y1 + y0, alpha=8).add_(y_mid, alpha=16)
    b = (torch.add(f0, f0, alpha=4).sub_(torch.add(f1, f1, alpha=2)).mul_(dt).add_(y0 * 18).add_(y1 * 14)
         .sub_(y_mid, alpha=32))
    c = torch.sub(f1, f0, alpha=4).mul_(dt).sub_(y0 * 11).sub_(torch.add(y1, y1, alpha=4)).add_(y_mid, alpha=16)
    return [y0, f0 * dt, c, b, a]


def _quartic_at(coefficients: list, x):
    """torchdiffeq 0.2.5's ``_interp_evaluate`` at ``x`` (a numpy scalar of the state's dtype): the powers of
    ``x`` rounded in that dtype, the terms added from the lowest."""
    total = coefficients[0] + float(x) * coefficients[1]
    power = x
    for coefficient in coefficients[2:]:
        power = power * x
        total = total + float(power) * coefficient
    return total


def _non_finite(method: str, t0: float, t1: float) -> SolverError:
    return SolverError(method, t0, f"the state became non-finite (nan or inf) in the step from t={t0:.10g} "
                       f"to t={t1:.10g}")


def _terms(weights) -> tuple:
    """``(first index, first weight, [(index, weight), ...])`` of the non-zero weights, as floats."""
    (j, coef), *rest = [(j, float(w)) for j, w in enumerate(weights) if w != 0]
    return j, coef, rest


class _Clock:
    """The stage times of a step, computed as torchdiffeq computes them, so that a time-dependent field
    sees the same times: in the state's dtype (``t0 + c h`` rounded at each operation, for float32), and
    one float below the step's end for the stages at ``c = 1`` (torchdiffeq's ``Perturb.PREV``)."""

    def __init__(self, dtype: torch.dtype, nodes: tuple):
        self.nodes = nodes
        self.scalar = {torch.float32: np.float32, torch.float16: np.float16}.get(dtype)
        if self.scalar is not None:
            self.nodes_in_dtype = tuple(self.scalar(c) for c in nodes)

    def stage_times(self, t0: float, h: float, t1: float) -> list:
        """``t_i = t0 + c_i h`` for the stages after the first; ``t1`` is ``t0 + h`` in float64."""
        if self.scalar is None:  # float64 (and bfloat16, which numpy lacks: computed in float64, no nudge)
            end = math.nextafter(t1, t0)
            return [end if c == 1.0 else t0 + c * h for c in self.nodes]
        t0_, h_ = self.scalar(t0), self.scalar(h)
        end = float(np.nextafter(self.scalar(t1), t0_))
        return [end if c == 1.0 else float(t0_ + c_ * h_) for c, c_ in zip(self.nodes, self.nodes_in_dtype)]
