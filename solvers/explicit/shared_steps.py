"""The adaptive explicit loop's default form: one step size for the whole state, its values on host scalars.

``AdaptiveRK.solve`` runs its loop over this or ``row_steps.RowSteps``. Here the times are Python
floats, the controller's values host scalars (``step_control.HOST_SCALARS``), and the stage sums
``AdaptiveRK.stage_sums``' form: the step's one sync is reading its error ratio.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..validation import all_finite
from .stage_sums import in_dtype
from .step_control import HOST_SCALARS
from .step_failures import non_finite


class SharedSteps:
    """One step for the whole state: ``t0`` a float, acceptance a bool, the counts ints."""

    ops = HOST_SCALARS

    def __init__(self, stepper, y0: torch.Tensor, times: list, keep_outputs: bool, method: str, direction: float):
        self.stepper, self.times, self.keep_outputs, self.method = stepper, times, keep_outputs, method
        self.direction = direction
        self.dtype, self.device = y0.dtype, y0.device
        self.clock = _Clock(y0.dtype, stepper._nodes[1:])
        self.sums = stepper.stage_sums(y0.dtype, y0.device, y0.numel())
        self.index, self.last = 1, len(times)
        self.outputs = [y0] if keep_outputs else []
        self.t0 = times[0]

    # -- the loop's values ----------------------------------------------------------------------------------------
    @staticmethod
    def counter() -> int:
        return 0

    @staticmethod
    def full(value: float) -> float:
        return value

    def active(self) -> bool:
        return self.index < self.last

    def as_time(self, t: float) -> torch.Tensor:
        return torch.tensor(t, dtype=self.dtype, device=self.device)

    def probe(self, func, y0: torch.Tensor, f0: torch.Tensor):
        """The initial step's probe: ``func`` one step of ``h0`` along the solve, the step summed in float64."""
        def evaluate(h0):
            step = self.direction * float(h0)
            return func(self.as_time(self.t0 + step), y0 + step * f0)
        return evaluate

    @staticmethod
    def rows_where(accept: bool, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
        return new if accept else old

    def output_time(self, row: int) -> float:
        return self.times[self.index]

    @staticmethod
    def row_words(row: int) -> str:
        return ""

    # -- the step's kernels ---------------------------------------------------------------------------------------
    def stages(self, func, y, f0, t0: float, h: float, t1: float) -> tuple:
        """``(k, y1, weights)``: the stages ``[k_0, ..., k_{s-1}]`` of one step, its result and the step's weights."""
        weights = self.sums.weights(h)
        times = torch.tensor(self.clock.stage_times(t0, h, t1), dtype=y.dtype, device=y.device).unbind(0)
        k = [f0]
        for row, time in enumerate(times):
            y_stage = self.sums.stage(y, k, row, weights)
            k.append(func(time, y_stage))
        return k, y_stage, weights

    def error(self, k: list, weights) -> torch.Tensor:
        return self.sums.total(k, self.stepper.stages - 1, weights)

    def emit(self, accept: bool, y, k: list, y1, weights, t0: float, h: float, t1: float, attempts: int) -> int:
        """Keeps the outputs an accepted step reached (interpolated, ``y1`` itself at its end); the attempts toward
        the next output (0 once one is reached)."""
        if not accept:
            return attempts
        times, direction, index = self.times, self.direction, self.index
        # An overflowing state can pass the error test (inf / inf scale = nan, but a derivative that does not
        # depend on y gives a zero error): one check per step that holds an output catches it.
        if (times[index] - t1) * direction <= 0 and not all_finite(y1):
            raise non_finite(self.method, t0, t1, "")
        interpolant = None
        while index < self.last and (times[index] - t1) * direction <= 0:
            if self.keep_outputs or index == self.last - 1:
                at = times[index]
                if interpolant is None:
                    interpolant = self._interpolant(y, y1, k, weights, h)
                if at == t1 and interpolant is None:
                    self.outputs.append(y1)
                else:  # torchdiffeq evaluates its quartic at the step's end too
                    self.outputs.append(self._dense_output(y, k, interpolant, h, t0, t1, at))
            index += 1
            attempts = 0
        self.index = index
        return attempts

    def results(self) -> list:
        return self.outputs

    def _interpolant(self, y0, y1, k: list, weights, h: float):
        """What the outputs inside the step just accepted are evaluated from: torchdiffeq's quartic, fitted as it
        fits it, where the sums are torchdiffeq's (``_dense_output`` otherwise takes the stage weights)."""
        if self.stepper._quartic and self.sums.torchdiffeq_bits:
            y_mid = self.sums.total(k, self.stepper.stages, weights).add_(y0)
            return _quartic_fit(y0, y1, y_mid, k[0], k[-1], float(in_dtype(y0.dtype, h)))
        return None

    def _dense_output(self, y0, k: list, interpolant, h: float, t0: float, t1: float, at: float) -> torch.Tensor:
        """The state at ``at`` inside the step from ``t0`` to ``t1``: torchdiffeq's quartic as it evaluates it, or
        ``y0 + h sum_i w_i(theta) k_i``."""
        if interpolant is not None:
            return _quartic_at(interpolant, in_dtype(y0.dtype, (at - t0) / (t1 - t0)))
        theta = (at - t0) / h
        out = y0
        for i, powers in self.stepper._dense:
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
