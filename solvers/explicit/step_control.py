"""torchdiffeq 0.2.5's step-size control, written once over per-row arithmetic (``row_arithmetic``): on
host scalars that round as torchdiffeq's tensors do (``HOST_SCALARS``: one step for the whole state), or
on ``(B,)`` float64 tensors (``ROW_TENSORS``: each batch row its own step, ``options={"per_row": True}``).

The rules are torchdiffeq's, so that ``node_rl.odeint`` takes the steps ``torchdiffeq.odeint``
takes: Hairer's initial step (``initial_step``), the error ratio
``norm(err / (atol + rtol max(|y0|, |y1|)))`` with an RMS norm by default, acceptance at a
ratio of at most 1, and the next step ``h min(ifactor, max(safety / ratio**(1/order), dfactor))``
with no shrink limit after an accepted step (``next_step``).

Each quantity is held in the dtype torchdiffeq holds it in, because in float32 the rounding of the
controller is what decides the steps at tight tolerances. torchdiffeq keeps times in its ``dtype``
option promoted with the state's (float64: the only value served in-house), so for a state of
dtype ``D``:

- the error ratio is computed in ``D`` (torch rounds ``rtol`` and ``atol`` to ``D``), the RMS norm
  as torchdiffeq's own tensor reduction in ``D`` (in float64, a faster one: ``HostScalars.norm``); it is read
  as the float it holds;
- the next step (``_optimal_step_size``), the clamp and the times ``t0 + dt`` are float64: the ratio
  converted exactly, the rest Python floats;
- the initial step (``_select_initial_step``) is computed in ``D`` (the dtype of the norm's values,
  to be exact) and handed back as float64; only its probe time ``t0 + h0`` is summed in float64.

Why host scalars and not tensors, as torchdiffeq keeps them: every comparison of a 0-d tensor is a
small operation of its own (and a device sync on a GPU), and torchdiffeq makes a dozen per step.
Here the step's one sync is reading the error ratio; everything else is arithmetic on floats, or
on numpy scalars where it is in float32: those round as torch's 0-d tensors do at every ``+ - * /``,
comparison and promotion. The two operations torch computes otherwise are written out as it does:
a power (in float64, then rounded: ``HostScalars.power``) and a number divided by a tensor (a
reciprocal, then a product: ``scalar_over``). On a GPU, torch's ``pow`` is CUDA's, which may differ from the host's in
the last bit. The step size carries no gradient (torchdiffeq's ``_optimal_step_size`` is under
``no_grad`` too), so a solve's gradient is that of its solution on the steps it took.

On row tensors each row is measured by the RMS over its own entries, and the ratio, the steps and the
initial step are float64 (the norms converted): the rules above, row by row, in torch's arithmetic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import torch

from ..row_arithmetic import FloatArithmetic, TensorArithmetic, power
from .stage_sums import in_dtype



class HostScalars(FloatArithmetic):
    """One step for the whole state: the controller's values as Python floats, or as NumPy scalars of the
    state's dtype where torchdiffeq computes in it (they round as torch's 0-d tensors do)."""

    @staticmethod
    def power(base, exponent: float):
        """torch's ``base ** exponent`` for a 0-d ``base``: computed in float64 and rounded to ``base``'s type
        (NumPy's float32 power rounds the exponent to float32 first, and differs in the last bits)."""
        return type(base)(power(float(base), exponent))

    @staticmethod
    def norm(control: StepControl, tensor: torch.Tensor) -> float:
        """``norm(tensor)`` as a float: the user's norm, or the root mean square."""
        if control.norm is not None:
            return float(control.norm(tensor))
        if tensor.dtype == torch.float64:
            # One kernel instead of ``_rms``'s three. It differs in the last bit, which moves a float64
            # solve's times by some 1e-11 and not its evaluations; in float32 the last bit moves steps.
            return float(torch.linalg.vector_norm(tensor)) / math.sqrt(tensor.numel())
        return float(_rms(tensor))

    @staticmethod
    def norm_in_dtype(control: StepControl, tensor: torch.Tensor):
        """``norm(tensor)`` as a NumPy scalar of the dtype torch gives it (the user's norm may promote)."""
        value = control.norm(tensor) if control.norm is not None else _rms(tensor)
        if isinstance(value, torch.Tensor):
            return in_dtype(value.dtype, value.item())
        return np.float64(value)

    @staticmethod
    def as_step(value) -> float:
        return float(value)


class RowTensors(TensorArithmetic):
    """Each batch row its own step: the controller's values as ``(B,)`` float64 tensors."""

    @staticmethod
    def norm(control: StepControl, tensor: torch.Tensor) -> torch.Tensor:
        """The RMS over each row's entries, in float64 (per-row steps take no user norm)."""
        return tensor.reshape(tensor.shape[0], -1).square().mean(1).sqrt().to(torch.float64)

    norm_in_dtype = norm

    @staticmethod
    def as_step(value) -> torch.Tensor:
        return value


HOST_SCALARS, ROW_TENSORS = HostScalars(), RowTensors()


@dataclass(frozen=True)
class StepControl:
    """The controller: tolerances, torchdiffeq's options and the step budget, and torchdiffeq's rules over
    ``ops``, the per-row arithmetic of the steps' form (``HOST_SCALARS``, the default, or ``ROW_TENSORS``)."""

    rtol: float
    atol: float
    norm: Optional[Callable] = None  # tensor -> 0-d tensor; None: RMS over every entry
    first_step: Optional[float] = None
    min_step: float = 0.0
    max_step: float = math.inf
    safety: float = 0.9
    ifactor: float = 10.0
    dfactor: float = 0.2
    max_num_steps: int = 2 ** 31 - 1  # attempted steps per output interval, as torchdiffeq counts them

    def clamp(self, dt, ops=HOST_SCALARS):
        """torchdiffeq's ``dt.clamp(min_step, max_step)``, a non-finite step becoming ``min_step``."""
        dt = ops.where(ops.isfinite(dt), dt, ops.full_like(dt, self.min_step))
        return ops.clamp_max(ops.clamp_min(dt, self.min_step), self.max_step)

    def error_ratio(self, error: torch.Tensor, y0: torch.Tensor, y1: torch.Tensor, ops=HOST_SCALARS):
        """``norm(error / (atol + rtol max(|y0|, |y1|)))`` in the state's dtype, read as a float (per row on row
        tensors); ``error`` is overwritten (no graph is kept)."""
        scale = torch.maximum(y0.abs(), y1.abs()).mul_(self.rtol).add_(self.atol)
        return ops.abs(ops.norm(self, error.div_(scale)))

    def next_step(self, dt, ratio, order: int, ops=HOST_SCALARS):
        """torchdiffeq's ``_optimal_step_size``: the step after one of size ``dt`` with this error ratio. A nan
        ratio gives a nan step, as torch.max and torch.min propagate it (``clamp`` makes it ``min_step``)."""
        dfactor = ops.where(ratio < 1, ops.full_like(ratio, 1.0), ops.full_like(ratio, self.dfactor))
        shrink = ops.divide(self.safety, ops.power(ratio, 1.0 / order))
        factor = ops.clamp_max(ops.maximum(shrink, dfactor), self.ifactor)
        factor = ops.where(ratio == 0, ops.full_like(ratio, self.ifactor), factor)
        return self.clamp(dt * factor, ops)

    def initial_step(self, probe: Callable, y0: torch.Tensor, f0: torch.Tensor, order: int, ops=HOST_SCALARS):
        """Hairer, Norsett and Wanner's first step (Solving ODEs I, II.4), as torchdiffeq selects it: its size,
        computed in the norm's dtype and handed back as float64.

        ``probe(h0)`` evaluates the field one step of size ``h0`` from the start, in the solve's direction, as
        torchdiffeq evaluates its probe: in the caller's grad mode, at a state in y0's graph, so that a field
        that differentiates inside its forward (a Hamiltonian network) can; only its value is kept. The
        exponent is ``1 / order`` (torchdiffeq passes ``order - 1`` and adds one back).
        """
        with torch.no_grad():
            scale = y0.abs().mul(self.rtol).add_(self.atol)
            d0 = ops.abs(ops.norm_in_dtype(self, y0 / scale))
            d1 = ops.abs(ops.norm_in_dtype(self, f0 / scale))
        with ops.errors_ignored():  # torch's scalars overflow and divide by zero without a warning
            h0 = ops.where((d0 < 1e-5) | (d1 < 1e-5), ops.full_like(d0, 1e-6), ops.abs(0.01 * d0 / d1))
        f1 = probe(h0).detach()
        with torch.no_grad():
            change = ops.norm_in_dtype(self, (f1 - f0) / scale)
        with ops.errors_ignored():
            d2 = ops.abs(change / h0)
            flat = (d1 <= 1e-15) & (d2 <= 1e-15)
            h1 = ops.where(flat, ops.maximum(ops.full_like(h0, 1e-6), h0 * 1e-3),
                           ops.power(ops.scalar_over(0.01, ops.maximum(d1, d2)), 1.0 / order))
            return ops.as_step(ops.minimum(100 * h0, ops.abs(h1)))


def _rms(tensor: torch.Tensor) -> torch.Tensor:
    """torchdiffeq's ``_rms_norm``, ``tensor.abs().pow(2).mean().sqrt()``: the same reduction in the same
    dtype, so that it rounds the same (``square`` is ``pow(2)``, and the ``abs`` before it changes no bit)."""
    return tensor.square().mean().sqrt()
