"""``options={"per_row": True}`` for dopri5, bosh3 and tsit5: each batch row steps with its own step size.

A batch whose rows differ in difficulty (a stiff-ish row beside easy ones) pays, with one shared step,
the smallest step any row needs, in every row. Here each row (``y0[i]``) has its own time, step size,
error ratio and acceptance, with the same rules as ``step_control`` applied row by row (the RMS over the
row's entries as the norm), so every row takes the steps it would take alone. The batch still moves
together: each attempt evaluates ``func`` once for all rows, and a row that has reached ``t[-1]`` is
carried along, masked, until the last row is done. ``func`` gets ``t`` as a ``(B, 1, ...)`` tensor, one
time per row, as for the other per-sample methods, and the statistics are per-row tensors.
"""

from __future__ import annotations

import torch

from ..errors import SolverError
from ..fields_with_autograd import first_evaluation
from ..stats import SolveStats
from ..validation import all_finite, check_derivative
from .adaptive_rk import STIFF_HINT, AdaptiveRK
from .step_control import StepControl


def _row_rms(x: torch.Tensor) -> torch.Tensor:
    return x.reshape(x.shape[0], -1).square().mean(1).sqrt().to(torch.float64)


class _Rows:
    """The per-row controller: torchdiffeq's rules on ``(B,)`` float64 tensors."""

    def __init__(self, control: StepControl, order: int):
        self.control, self.order = control, order

    def clamp(self, dt):
        c = self.control
        return torch.where(torch.isfinite(dt), dt, torch.full_like(dt, c.min_step)).clamp(c.min_step, c.max_step)

    def next_step(self, dt, ratio):
        c = self.control
        dfactor = torch.where(ratio < 1, torch.ones_like(ratio), torch.full_like(ratio, c.dfactor))
        factor = torch.minimum(torch.full_like(ratio, c.ifactor), torch.maximum(c.safety / ratio ** (1.0 / self.order),
                                                                                  dfactor))
        factor = torch.where(ratio == 0, torch.full_like(ratio, c.ifactor), factor)
        return self.clamp(dt * factor)

    def initial_step(self, func, t0, y0, f0, direction, row_shape):
        c = self.control
        with torch.no_grad():
            scale = y0.abs().mul(c.rtol).add_(c.atol)
            d0, d1 = _row_rms(y0 / scale), _row_rms(f0 / scale)
            h0 = torch.where((d0 < 1e-5) | (d1 < 1e-5), torch.full_like(d0, 1e-6), 0.01 * d0 / d1).abs()
            step = (direction * h0).to(y0.dtype).view(row_shape)
        # The probe is evaluated as torchdiffeq evaluates its own: in the caller's grad mode, at a state in
        # y0's graph, so that a field that differentiates inside its forward can; only its value is kept.
        f1 = func(t0 + step, y0 + step * f0).detach()
        with torch.no_grad():
            d2 = (_row_rms((f1 - f0) / scale) / h0).abs()
            flat = (d1 <= 1e-15) & (d2 <= 1e-15)
            h1 = torch.where(flat, torch.maximum(torch.full_like(h0, 1e-6), h0 * 1e-3),
                             (0.01 / torch.maximum(d1, d2)) ** (1.0 / self.order))
        return torch.minimum(100 * h0, h1.abs())


def solve_per_row(stepper: AdaptiveRK, func, y0: torch.Tensor, times: list, control: StepControl, *,
                  keep_outputs: bool = True, method: str = ""):
    """``y`` at every time in ``times`` (floats), each row with its own steps; per-row statistics."""
    batch, dtype, device = y0.shape[0], y0.dtype, y0.device
    row_shape = (batch,) + (1,) * (y0.dim() - 1)
    direction = 1.0 if times[-1] > times[0] else -1.0
    rows = _Rows(control, stepper.order)
    wanted = torch.tensor(times, dtype=torch.float64, device=device)
    t0 = torch.full((batch,), times[0], dtype=torch.float64, device=device)
    # Decides, for a graph-free solve, whether func differentiates inside (fields_with_autograd).
    func, f0 = first_evaluation(func, t0.to(dtype).view(row_shape), y0, method)
    check_derivative(f0, y0, method)
    if not all_finite(f0):
        raise SolverError(method, times[0], "the derivative at the initial state is nan or inf")
    if control.first_step is None:
        dt = rows.initial_step(func, t0.to(dtype).view(row_shape), y0, f0, direction, row_shape)
        nfe = torch.full((batch,), 2, dtype=torch.long, device=device)
    else:
        dt = torch.full((batch,), control.first_step, dtype=torch.float64, device=device)
        nfe = torch.ones(batch, dtype=torch.long, device=device)
    outputs = [y0] + [None] * (len(times) - 1)
    next_output = torch.ones(batch, dtype=torch.long, device=device)
    attempts = torch.zeros(batch, dtype=torch.long, device=device)
    steps, rejected = torch.zeros_like(attempts), torch.zeros_like(attempts)
    y, active = y0, next_output < len(times)
    while bool(active.any()):
        dt = rows.clamp(dt)
        if bool((attempts >= control.max_num_steps).any()):
            raise SolverError(method, float(t0[attempts >= control.max_num_steps][0]),
                              f"step budget exhausted: {control.max_num_steps} attempted steps in a row toward its "
                              f"next output; raise options['max_num_steps'], or {STIFF_HINT}", budget=True)
        h = torch.where(active, direction * dt, torch.zeros_like(dt))  # a finished row stands still
        t1 = t0 + h
        if bool((active & (t1 == t0)).any()):
            raise SolverError(method, float(t0[active & (t1 == t0)][0]), "step size underflow in a row; " + STIFF_HINT,
                              finite=True)
        k, y1 = _stages(stepper, func, y, f0, t0, h, t1, row_shape)
        ratio = _error_ratio(stepper, k, h.to(dtype).view(row_shape), y, y1, control)
        if bool((active & torch.isnan(ratio)).any()):
            raise SolverError(method, float(t0[active & torch.isnan(ratio)][0]),
                              "the state of a row became non-finite (nan or inf)")
        accept = active & ((ratio <= 1) | (dt <= control.min_step))
        attempts += active
        nfe += active * (stepper.stages - 1)
        steps += accept
        rejected += active & ~accept
        _emit(stepper, outputs, wanted, next_output, attempts, accept, y, k, y1, t0, h, t1, direction, row_shape,
              keep_outputs, method)
        accept_rows = accept.view(row_shape)
        y, f0 = torch.where(accept_rows, y1, y), torch.where(accept_rows, k[-1], f0)
        t0 = torch.where(accept, t1, t0)
        dt = torch.where(active, rows.next_step(dt, ratio), dt)
        active = next_output < len(times)
    if not keep_outputs:
        outputs = [outputs[-1]]
    return outputs, SolveStats(nfe=nfe, steps=steps, rejected=rejected)


def _stages(stepper: AdaptiveRK, func, y, f0, t0, h, t1, row_shape):
    dtype = y.dtype
    h_rows = h.to(dtype).view(row_shape)
    end = torch.nextafter(t1.to(dtype), t0.to(dtype))  # torchdiffeq's Perturb.PREV, row by row
    k = [f0]
    y_stage = y
    for c, (j, coef, rest) in zip(stepper._nodes[1:], stepper._stage_terms):
        time = end if c == 1.0 else (t0 + c * h).to(dtype)
        y_stage = torch.addcmul(y, k[j], h_rows, value=coef)
        for j, coef in rest:
            y_stage.addcmul_(k[j], h_rows, value=coef)
        k.append(func(time.view(row_shape), y_stage))
    return k, y_stage


def _error_ratio(stepper: AdaptiveRK, k, h_rows, y0, y1, control: StepControl):
    with torch.no_grad():
        j, coef, rest = stepper._error_terms
        error = torch.mul(k[j], h_rows).mul_(coef)
        for j, coef in rest:
            error.addcmul_(k[j], h_rows, value=coef)
        scale = torch.maximum(y0.abs(), y1.abs()).mul_(control.rtol).add_(control.atol)
        return _row_rms(error.div_(scale))


def _emit(stepper, outputs, wanted, next_output, attempts, accept, y, k, y1, t0, h, t1, direction, row_shape,
          keep_outputs, method):
    """Writes, for each accepted row, the outputs its step reached (several, if it passed several times)."""
    last = len(outputs) - 1
    while True:
        index = next_output.clamp(max=last)
        at = wanted[index]
        due = accept & (next_output <= last) & ((at - t1) * direction <= 0)
        if not bool(due.any()):
            return
        if not all_finite(torch.where(due.view(row_shape), y1, torch.zeros_like(y1))):
            raise SolverError(method, float(t0[due][0]), "the state of a row became non-finite (nan or inf)")
        theta = ((at - t0) / torch.where(h == 0, torch.ones_like(h), h)).to(y.dtype)
        value = torch.where((at == t1).view(row_shape), y1, _dense(stepper, y, k, h, theta, row_shape))
        for j in torch.unique(index[due]).tolist():
            rows = (due & (index == j)).view(row_shape)
            if keep_outputs or j == last:
                outputs[j] = torch.where(rows, value, outputs[j] if outputs[j] is not None else torch.zeros_like(y))
        next_output += due
        attempts[due] = 0


def _dense(stepper: AdaptiveRK, y0, k, h, theta, row_shape):
    """``y0 + h sum_i w_i(theta) k_i``, ``theta`` one value per row."""
    out = y0
    h_rows = h.to(y0.dtype)
    for i, powers in stepper._dense:
        weight, power = torch.zeros_like(theta), torch.ones_like(theta)
        for coef in powers:
            power = power * theta
            weight = weight + coef * power
        out = torch.addcmul(out, k[i], (h_rows * weight).view(row_shape))
    return out
