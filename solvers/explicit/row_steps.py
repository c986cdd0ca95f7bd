"""The adaptive explicit loop's per-row form, ``options={"per_row": True}`` for dopri5, bosh3 and tsit5: each
batch row steps with its own step size.

A batch whose rows differ in difficulty (a stiff-ish row beside easy ones) pays, with one shared step,
the smallest step any row needs, in every row. Here each row (``y0[i]``) has its own time, step size,
error ratio and acceptance: ``AdaptiveRK.solve``'s loop and ``StepControl``'s rules on ``(B,)`` tensors
(``step_control.ROW_TENSORS``, the RMS over the row's entries as the norm), so every row takes the steps
it would take alone. The batch still moves together: each attempt evaluates ``func`` once for all rows,
and a row that has reached ``t[-1]`` is carried along, masked, until the last row is done. ``func`` gets
``t`` as a ``(B, 1, ...)`` tensor, one time per row, as for the other per-sample methods, and the
statistics are per-row tensors.
"""

from __future__ import annotations

import torch

from ..validation import all_finite
from .step_control import ROW_TENSORS
from .step_failures import non_finite


class RowSteps:
    """Each row its own step: ``t0``, ``h``, the acceptance and the counts ``(B,)`` tensors."""

    ops = ROW_TENSORS

    def __init__(self, stepper, y0: torch.Tensor, times: list, keep_outputs: bool, method: str, direction: float):
        self.stepper, self.keep_outputs, self.method, self.direction = stepper, keep_outputs, method, direction
        self.batch, self.dtype, self.device = y0.shape[0], y0.dtype, y0.device
        self.row_shape = (self.batch,) + (1,) * (y0.dim() - 1)
        self.sums = RowSums(stepper)
        self.wanted = torch.tensor(times, dtype=torch.float64, device=self.device)
        self.next_output = torch.ones(self.batch, dtype=torch.long, device=self.device)
        self.outputs = [y0] + [None] * (len(times) - 1)
        self.t0 = torch.full((self.batch,), times[0], dtype=torch.float64, device=self.device)

    # -- the loop's values ----------------------------------------------------------------------------------------
    def counter(self) -> torch.Tensor:
        return torch.zeros(self.batch, dtype=torch.long, device=self.device)

    def full(self, value: float) -> torch.Tensor:
        return torch.full((self.batch,), value, dtype=torch.float64, device=self.device)

    def active(self) -> torch.Tensor:
        return self.next_output < len(self.outputs)

    def as_time(self, t: torch.Tensor) -> torch.Tensor:
        """Per-row times as ``func`` gets them: ``(B, 1, ...)`` in the state's dtype."""
        return t.to(self.dtype).view(self.row_shape)

    def probe(self, func, y0: torch.Tensor, f0: torch.Tensor):
        """The initial step's probe: ``func`` one step of ``h0`` along the solve, each row's step in the state's
        dtype."""
        def evaluate(h0):
            step = (self.direction * h0).to(self.dtype).view(self.row_shape)
            return func(self.as_time(self.t0) + step, y0 + step * f0)
        return evaluate

    def rows_where(self, accept: torch.Tensor, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
        return torch.where(accept.view(self.row_shape), new, old)

    def output_time(self, row: int) -> float:
        return float(self.wanted[self.next_output[row].clamp(max=len(self.outputs) - 1)])

    @staticmethod
    def row_words(row: int) -> str:
        return f" of batch row {row}"

    # -- the step's kernels ---------------------------------------------------------------------------------------
    def stages(self, func, y, f0, t0, h, t1) -> tuple:
        """``(k, y1, h_rows)``: the stages of one step of every row, its result, and each row's ``h`` as a factor."""
        dtype = y.dtype
        h_rows = self.sums.weights(h, self.row_shape, dtype)
        end = torch.nextafter(t1.to(dtype), t0.to(dtype))  # torchdiffeq's Perturb.PREV, row by row
        k = [f0]
        for row, c in enumerate(self.stepper._nodes[1:]):
            time = end if c == 1.0 else (t0 + c * h).to(dtype)
            y_stage = self.sums.stage(y, k, row, h_rows)
            k.append(func(time.view(self.row_shape), y_stage))
        return k, y_stage, h_rows

    def error(self, k: list, h_rows) -> torch.Tensor:
        return self.sums.total(k, self.stepper.stages - 1, h_rows)

    def emit(self, accept, y, k: list, y1, h_rows, t0, h, t1, attempts):
        """Writes, for each accepted row, the outputs its step reached (several, if it passed several times); the
        attempts toward each row's next output (0 where one is reached)."""
        last = len(self.outputs) - 1
        direction, next_output, row_shape = self.direction, self.next_output, self.row_shape
        while True:
            at = self.wanted[next_output.clamp(max=last)]
            due = accept & (next_output <= last) & ((at - t1) * direction <= 0)
            if not bool(due.any()):
                return attempts
            if not all_finite(torch.where(due.view(row_shape), y1, torch.zeros_like(y1))):
                row = int(due.nonzero()[0])
                raise non_finite(self.method, float(t0[row]), float(t1[row]), self.row_words(row))
            theta = ((at - t0) / torch.where(h == 0, torch.ones_like(h), h)).to(y.dtype)
            value = torch.where((at == t1).view(row_shape), y1, self._dense(y, k, h, theta))
            for j in torch.unique(next_output[due]).tolist():
                rows = (due & (next_output == j)).view(row_shape)
                if self.keep_outputs or j == last:
                    outputs = self.outputs
                    outputs[j] = torch.where(rows, value, outputs[j] if outputs[j] is not None else torch.zeros_like(y))
            next_output += due
            attempts[due] = 0

    def results(self) -> list:
        return self.outputs if self.keep_outputs else [self.outputs[-1]]

    def _dense(self, y0, k: list, h, theta):
        """``y0 + h sum_i w_i(theta) k_i``, ``theta`` one value per row."""
        out = y0
        h_rows = h.to(y0.dtype)
        for i, powers in self.stepper._dense:
            weight, power = torch.zeros_like(theta), torch.ones_like(theta)
            for coef in powers:
                power = power * theta
                weight = weight + coef * power
            out = torch.addcmul(out, k[i], (h_rows * weight).view(self.row_shape))
        return out


class RowSums:
    """The stage sums with one ``h`` per row: ``addcmul`` by the rows' ``h`` for each non-zero weight (the
    ``stage_sums`` interface, the weights being ``h`` as a ``(B, 1, ...)`` factor)."""

    def __init__(self, stepper):
        self.terms = stepper._stage_terms + [stepper._error_terms]

    @staticmethod
    def weights(h: torch.Tensor, row_shape: tuple, dtype: torch.dtype) -> torch.Tensor:
        return h.to(dtype).view(row_shape)

    def stage(self, y, k: list, row: int, h_rows) -> torch.Tensor:
        j, coef, rest = self.terms[row]
        out = torch.addcmul(y, k[j], h_rows, value=coef)
        for j, coef in rest:
            out.addcmul_(k[j], h_rows, value=coef)
        return out

    def total(self, k: list, row: int, h_rows) -> torch.Tensor:
        j, coef, rest = self.terms[row]
        out = torch.mul(k[j], h_rows).mul_(coef)
        for j, coef in rest:
            out.addcmul_(k[j], h_rows, value=coef)
        return out
