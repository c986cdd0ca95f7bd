"""torchdiffeq 0.2.5's step-size control, on Python floats.

The rules are torchdiffeq's, so that ``node_rl.odeint`` takes the steps ``torchdiffeq.odeint``
takes: Hairer's initial step (``initial_step``), the error ratio
``norm(err / (atol + rtol max(|y0|, |y1|)))`` with an RMS norm by default, acceptance at a
ratio of at most 1, and the next step ``h min(ifactor, max(safety / ratio**(1/order), dfactor))``
with no shrink limit after an accepted step (``next_step``).

Why floats and not tensors, as torchdiffeq keeps them: every comparison of a 0-d tensor is a
small operation of its own (and a device sync on a GPU), and torchdiffeq makes a dozen per step.
Here the step's one sync is reading the error ratio; everything else is arithmetic on floats.
The step size carries no gradient (torchdiffeq's ``_optimal_step_size`` is under ``no_grad``
too), so a solve's gradient is that of its solution on the steps it took.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional

import torch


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
        return float(torch.linalg.vector_norm(tensor)) / math.sqrt(tensor.numel())

    def error_ratio(self, error: torch.Tensor, y0: torch.Tensor, y1: torch.Tensor) -> float:
        """``norm(error / (atol + rtol max(|y0|, |y1|)))``; ``error`` is overwritten (no graph is kept)."""
        scale = torch.maximum(y0.abs(), y1.abs()).mul_(self.rtol).add_(self.atol)
        return self.measure(error.div_(scale))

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

    def initial_step(self, func, t0: torch.Tensor, y0: torch.Tensor, f0: torch.Tensor, order: int,
                     direction: float) -> float:
        """Hairer, Norsett and Wanner's first step (Solving ODEs I, II.4), as torchdiffeq selects it:
        its size, to be taken in ``direction`` (1.0 or -1.0).

        The exponent is ``1 / order`` (torchdiffeq passes ``order - 1`` and adds one back). Costs one
        evaluation of ``func``, at ``t0 + direction h0``; ``t0`` is a 0-d tensor of the state's dtype.
        """
        with torch.no_grad():
            scale = y0.abs().mul(self.rtol).add_(self.atol)
            d0 = abs(self.measure(y0 / scale))
            d1 = abs(self.measure(f0 / scale))
            h0 = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else abs(0.01 * d0 / d1)
            f1 = func(t0 + direction * h0, y0 + (direction * h0) * f0)
            d2 = abs(self.measure((f1 - f0) / scale) / h0)
            if d1 <= 1e-15 and d2 <= 1e-15:
                h1 = max(1e-6, h0 * 1e-3)
            else:
                h1 = (0.01 / max(d1, d2)) ** (1.0 / order)
        return min(100 * h0, abs(h1))
