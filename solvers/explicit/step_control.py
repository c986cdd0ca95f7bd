"""torchdiffeq 0.2.5's step-size control, on host scalars that round as its tensors do.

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
  as torchdiffeq's own tensor reduction in ``D`` (in float64, a faster one: ``measure``); it is read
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
a power (in float64, then rounded: ``_power``) and a number divided by a tensor (a reciprocal, then
a product: ``_divided``). On a GPU, torch's ``pow`` is CUDA's, which may differ from the host's in
the last bit. The step size carries no gradient (torchdiffeq's ``_optimal_step_size`` is under
``no_grad`` too), so a solve's gradient is that of its solution on the steps it took.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import torch

# The host scalar of each state dtype the adaptive pairs take (float16 and bfloat16 are refused for them).
_HOST_SCALARS = {torch.float32: np.float32, torch.float64: np.float64}


@dataclass(frozen=True)
class StepControl:
    """The controller's settings: tolerances, torchdiffeq's options and the step budget."""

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

    def clamp(self, dt: float) -> float:
        """torchdiffeq's ``dt.clamp(min_step, max_step)``, a non-finite step becoming ``min_step``."""
        if not math.isfinite(dt):
            return self.min_step
        return min(max(dt, self.min_step), self.max_step)

    def measure(self, tensor: torch.Tensor) -> float:
        """``norm(tensor)`` as a float: the user's norm, or the root mean square."""
        if self.norm is not None:
            return float(self.norm(tensor))
        if tensor.dtype == torch.float64:
            # One kernel instead of ``_rms``'s three. It differs in the last bit, which moves a float64
            # solve's times by some 1e-11 and not its evaluations; in float32 the last bit moves steps.
            return float(torch.linalg.vector_norm(tensor)) / math.sqrt(tensor.numel())
        return float(_rms(tensor))

    def error_ratio(self, error: torch.Tensor, y0: torch.Tensor, y1: torch.Tensor) -> float:
        """``norm(error / (atol + rtol max(|y0|, |y1|)))`` in the state's dtype, as a float; ``error`` is
        overwritten (no graph is kept)."""
        scale = torch.maximum(y0.abs(), y1.abs()).mul_(self.rtol).add_(self.atol)
        return abs(self.measure(error.div_(scale)))

    def next_step(self, dt: float, ratio: float, order: int) -> float:
        """torchdiffeq's ``_optimal_step_size``: the step after one of size ``dt`` with this error ratio."""
        if ratio == 0:
            return self.clamp(dt * self.ifactor)
        dfactor = 1.0 if ratio < 1 else self.dfactor
        try:
            shrink = self.safety / ratio ** (1.0 / order)
        except (OverflowError, ZeroDivisionError):
            shrink = math.nan
        # torch.max and torch.min propagate nan, so a nan ratio gives a nan step, as in torchdiffeq.
        factor = math.nan if math.isnan(shrink) else min(self.ifactor, max(shrink, dfactor))
        return self.clamp(dt * factor)

    def initial_step(self, func, t0: float, y0: torch.Tensor, f0: torch.Tensor, order: int,
                     direction: float) -> float:
        """Hairer, Norsett and Wanner's first step (Solving ODEs I, II.4), as torchdiffeq selects it:
        its size, to be taken in ``direction`` (1.0 or -1.0), computed in the state's dtype.

        The exponent is ``1 / order`` (torchdiffeq passes ``order - 1`` and adds one back). Costs one
        evaluation of ``func``, at ``t0 + direction h0``.
        """
        state = _HOST_SCALARS.get(y0.dtype, np.float64)
        with torch.no_grad():
            scale = y0.abs().mul(self.rtol).add_(self.atol)
            d0 = abs(self._host_norm(y0 / scale))
            d1 = abs(self._host_norm(f0 / scale))
        with np.errstate(all="ignore"):  # torch's scalars overflow and divide by zero without a warning
            h0 = state(1e-6) if d0 < 1e-5 or d1 < 1e-5 else abs(0.01 * d0 / d1)
        step = direction * float(h0)
        # The probe is evaluated as torchdiffeq evaluates it: in the caller's grad mode, at a state in y0's
        # graph, so that a field that differentiates inside its forward (a Hamiltonian network) can. Only
        # its value is kept.
        probe_time = torch.tensor(t0 + step, dtype=y0.dtype, device=y0.device)
        f1 = func(probe_time, y0 + step * f0).detach()
        with torch.no_grad():
            change = self._host_norm((f1 - f0) / scale)
        with np.errstate(all="ignore"):
            d2 = abs(change / h0)
            if d1 <= 1e-15 and d2 <= 1e-15:
                h1 = np.maximum(state(1e-6), h0 * 1e-3)
            else:
                h1 = _power(_divided(0.01, max(d1, d2)), 1.0 / order)
            return float(np.minimum(100 * h0, abs(h1)))

    def _host_norm(self, tensor: torch.Tensor):
        """``norm(tensor)`` as a host scalar of the dtype torch gives it (the user's norm may promote)."""
        value = self.norm(tensor) if self.norm is not None else _rms(tensor)
        if isinstance(value, torch.Tensor):
            return _HOST_SCALARS.get(value.dtype, np.float64)(value.item())
        return np.float64(value)


def _rms(tensor: torch.Tensor) -> torch.Tensor:
    """torchdiffeq's ``_rms_norm``, ``tensor.abs().pow(2).mean().sqrt()``: the same reduction in the same
    dtype, so that it rounds the same (``square`` is ``pow(2)``, and the ``abs`` before it changes no bit)."""
    return tensor.square().mean().sqrt()


def _power(base, exponent: float):
    """torch's ``base ** exponent`` for a 0-d ``base``: computed in float64 and rounded to ``base``'s dtype
    (numpy's float32 power rounds the exponent to float32 first, and differs in the last bits)."""
    return type(base)(float(base) ** exponent)


def _divided(number: float, x):
    """torch's ``number / x`` for a 0-d ``x`` (``Tensor.__rtruediv__``): ``x.reciprocal() * number``, rounded twice."""
    return (1 / x) * number
