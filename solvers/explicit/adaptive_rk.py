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

import torch

from ..errors import SolverError
from ..fields_with_autograd import first_evaluation
from ..stats import SolveStats
from ..validation import all_finite, check_derivative
from .embedded_tableaux import EmbeddedTableau
from .row_steps import RowSteps
from .shared_steps import SharedSteps
from .stage_sums import CHAINED_FROM, FusedSums, torchdiffeq_sums
from .step_control import StepControl
from .step_failures import budget_exhausted, non_finite, underflow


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
              method: str = "", per_row: bool = False) -> tuple[list, SolveStats]:
        """``y`` at every time in ``times`` (floats, strictly monotonic), or only at the last one.

        ``per_row``: each batch row (``y0[i]``) with its own steps (``row_steps``), the statistics per row;
        else one step for the whole state (``shared_steps``). Returns the list of states and the statistics.
        Raises SolverError for a step-size underflow, a non-finite state or an exhausted budget.
        """
        direction = 1.0 if times[-1] > times[0] else -1.0
        steps = (RowSteps if per_row else SharedSteps)(self, y0, times, keep_outputs, method, direction)
        ops = steps.ops
        if len(times) < 2:
            return [y0], SolveStats(nfe=steps.counter(), steps=steps.counter(), rejected=steps.counter())
        t0 = steps.t0
        # Decides, for a graph-free solve, whether func differentiates inside (fields_with_autograd).
        func, f0 = first_evaluation(func, steps.as_time(t0), y0, method)
        check_derivative(f0, y0, method)
        if not all_finite(f0):
            raise SolverError(method, times[0], "the derivative at the initial state is nan or inf")
        if control.first_step is None:
            dt = control.initial_step(steps.probe(func, y0, f0), y0, f0, self.order, ops)
            nfe = 2
        else:
            dt = steps.full(control.first_step)
            nfe = 1
        y, attempts, accepted, rejected = y0, steps.counter(), steps.counter(), steps.counter()
        active = steps.active()
        while ops.any(active):
            dt = control.clamp(dt, ops)
            exhausted = attempts >= control.max_num_steps
            if ops.any(exhausted):
                row = ops.first(exhausted)
                raise budget_exhausted(method, float(ops.at(t0, row)), control.max_num_steps, steps.output_time(row),
                                       steps.row_words(row))
            h = ops.where(active, direction * dt, ops.full_like(dt, 0.0))  # a finished row stands still
            t1 = t0 + h
            stalled = active & (t1 == t0)
            if ops.any(stalled):
                row = ops.first(stalled)
                raise underflow(method, float(ops.at(t0, row)), float(ops.at(dt, row)), steps.row_words(row))
            k, y1, weights = steps.stages(func, y, f0, t0, h, t1)
            with torch.no_grad():  # the controller's input only: no graph
                ratio = control.error_ratio(steps.error(k, weights), y, y1, ops)
            broken = active & ops.isnan(ratio)
            if ops.any(broken):
                row = ops.first(broken)
                raise non_finite(method, float(ops.at(t0, row)), float(ops.at(t1, row)), steps.row_words(row))
            accept = active & ((ratio <= 1) | (dt <= control.min_step))
            attempts = attempts + active
            accepted = accepted + accept
            rejected = rejected + (active & ops.not_(accept))
            attempts = steps.emit(accept, y, k, y1, weights, t0, h, t1, attempts)
            y, f0 = steps.rows_where(accept, y1, y), steps.rows_where(accept, k[-1], f0)
            t0 = ops.where(accept, t1, t0)
            dt = ops.where(active, control.next_step(dt, ratio, self.order, ops), dt)
            active = steps.active()
        nfe = nfe + (accepted + rejected) * (self.stages - 1)
        return steps.results(), SolveStats(nfe=nfe, steps=accepted, rejected=rejected)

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


def _terms(weights) -> tuple:
    """``(first index, first weight, [(index, weight), ...])`` of the non-zero weights, as floats."""
    (j, coef), *rest = [(j, float(w)) for j, w in enumerate(weights) if w != 0]
    return j, coef, rest

