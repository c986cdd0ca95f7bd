"""The arithmetic of the adaptive implicit loop's rows, in the two forms the loop runs on.

``adaptive.py`` writes its loop and ``step_size.py`` its controller once, over one of these:

- ``TorchOps``: a batch, each per-row value a ``(B,)`` tensor and the state ``(B, D)``; every row
  steps with its own ``h``, and ``where`` picks per row.
- ``FloatOps``: one row on the CPU (the host path), each per-row value a Python float, int or bool
  and the state a ``(D,)`` NumPy array. A single small row makes each torch op cost microseconds
  of dispatch for a few flops (radau5 spent 5x its field's time in them).

Their per-row arithmetic (``where``, ``minimum``, ``power``, ...) is ``row_arithmetic``'s, which the
explicit family's controller is written over too; here they add the states, the problem and the
outputs.

The Newton monitor (``newton.py``) also runs on ``NumpyOps``: a CPU batch's convergence tests on
NumPy views of its norms, some twenty ops per iteration that NumPy dispatches at a fraction of
torch's cost.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..row_arithmetic import ArrayArithmetic, FloatArithmetic, TensorArithmetic
from .host_problem import HostProblem


def error_scale(atol, rtol, magnitude: torch.Tensor) -> torch.Tensor:
    """``atol + rtol |y|``, kept positive so that a zero component with ``atol=0`` divides as 0."""
    return (atol + rtol * magnitude).clamp_min(torch.finfo(magnitude.dtype).tiny)


def rms(x: torch.Tensor) -> torch.Tensor:
    """Root-mean-square over every dimension but the first (the row)."""
    flat = x.reshape(x.shape[0], -1)
    return torch.linalg.vector_norm(flat, dim=1) / math.sqrt(flat.shape[1])


class FloatOps(FloatArithmetic):
    """One row on the CPU: Python floats, ints and bools per row, ``(D,)`` NumPy arrays for states;
    ``func`` and its Jacobians through ``HostProblem``."""

    def __init__(self, setup):
        self.problem = HostProblem(setup)
        self.batched = setup.batched
        self.dtype = torch.empty(0, dtype=setup.rows.dtype).numpy().dtype

    # -- per-row values (the rest: FloatArithmetic) ----------------------------------------------
    @staticmethod
    def full(value, dtype=None):
        return value

    @staticmethod
    def like(mask, value):
        return value

    @staticmethod
    def as_float64(value) -> float:
        return float(value)

    @staticmethod
    def min_step(t: float, direction: float) -> float:
        """Ten ulps of ``t`` towards the end: the smallest step this time resolution allows."""
        return 10 * abs(math.nextafter(t, direction * math.inf) - t)

    # -- times, states and the problem -----------------------------------------------------------
    @staticmethod
    def times(t: torch.Tensor) -> list:
        return t.detach().to(torch.float64).tolist()

    @staticmethod
    def output_time(times, index):
        return times[min(index, len(times) - 1)]

    @staticmethod
    def initial_state(rows: torch.Tensor) -> np.ndarray:
        return rows.detach()[0].numpy().copy()

    def per_row(self, value: float):
        """``value`` as a factor of a state, in the state's dtype (``TorchOps``: ``value.to(dtype)[:, None]``)."""
        return self.dtype.type(value)

    magnitude = staticmethod(np.abs)
    zeros_like = staticmethod(np.zeros_like)

    @staticmethod
    def error_scale(atol: float, rtol: float, magnitude: np.ndarray) -> np.ndarray:
        """``newton.error_scale`` on NumPy: ``atol + rtol |y|``, kept positive."""
        return np.maximum(atol + rtol * magnitude, np.finfo(magnitude.dtype).tiny)

    @staticmethod
    def rms(x: np.ndarray) -> float:
        """Root-mean-square of all components (``newton.rms`` of one row)."""
        flat = x.reshape(-1)
        return float(np.sqrt(np.dot(flat, flat)) / math.sqrt(flat.size))

    @staticmethod
    def all_finite(x: np.ndarray) -> bool:
        return bool(np.isfinite(x).all())

    @staticmethod
    def last_stage(z: np.ndarray) -> np.ndarray:
        return z[-1]

    @staticmethod
    def rows_where(mask, new, old):
        return new if mask else old

    def evaluate(self, t, y: np.ndarray) -> np.ndarray:
        return self.problem(t, y)

    def jacobian(self, t: float, y: np.ndarray) -> np.ndarray:
        return self.problem.jacobian(t, y)

    # -- what the loop hands back ----------------------------------------------------------------
    @staticmethod
    def as_record(value) -> torch.Tensor:
        """A per-row value or a state as the ``(1, ...)`` tensor a step record keeps."""
        if isinstance(value, np.ndarray):
            return torch.from_numpy(value)[None]
        return torch.tensor([value], dtype=torch.float64 if isinstance(value, float) else None)

    @staticmethod
    def store_outputs(outputs: list, reached, next_output, y):
        outputs[next_output] = y

    @staticmethod
    def stack_outputs(outputs: list) -> torch.Tensor:
        return torch.from_numpy(np.stack(outputs))[:, None, :]

    def counts(self, value) -> torch.Tensor:
        return torch.tensor([value] if self.batched else value)


class NumpyOps(ArrayArithmetic):
    """``(B,)`` NumPy arrays: what the Newton monitor needs of a CPU batch's rows."""

    where = staticmethod(np.where)
    isfinite = staticmethod(np.isfinite)

    @staticmethod
    def like(mask, value):
        return np.full(mask.shape, value)


class TorchOps(TensorArithmetic):
    """A batch: ``(B,)`` tensors per row, ``(B, D)`` states; ``func`` and its Jacobians as the setup has them."""

    magnitude = staticmethod(torch.abs)
    zeros_like = staticmethod(torch.zeros_like)
    error_scale = staticmethod(error_scale)

    def __init__(self, setup):
        self.field, self.jacobian = setup.field, setup.jacobian
        self.rows = setup.rows.shape[0]
        self.batched = setup.batched
        self.dtype, self.device = setup.rows.dtype, setup.rows.device

    @staticmethod
    def like(mask, value):
        return torch.full(mask.shape, value, device=mask.device)

    def full(self, value, dtype=torch.float64):
        return torch.full((self.rows,), value, dtype=dtype, device=self.device)

    @staticmethod
    def as_float64(value):
        return value.to(torch.float64)

    @staticmethod
    def min_step(t, direction):
        return 10 * (torch.nextafter(t, t + direction * math.inf) - t).abs()

    def times(self, t: torch.Tensor) -> torch.Tensor:
        return t.detach().to(torch.float64)

    @staticmethod
    def output_time(times, index):
        return times[index.clamp(max=len(times) - 1)]

    @staticmethod
    def initial_state(rows: torch.Tensor) -> torch.Tensor:
        return rows.detach()

    def per_row(self, value):
        return value.to(self.dtype)[:, None]

    @staticmethod
    def rms(x):
        return rms(x).double()

    @staticmethod
    def all_finite(x) -> bool:
        return bool(torch.isfinite(x).all())

    @staticmethod
    def last_stage(z):
        return z[:, -1]

    @staticmethod
    def rows_where(mask, new, old):
        return torch.where(mask.view(-1, *[1] * (new.ndim - 1)), new, old)

    def evaluate(self, t, y):
        return self.field(t, y)

    @staticmethod
    def as_record(value) -> torch.Tensor:
        return value

    @staticmethod
    def store_outputs(outputs: list, reached, next_output, y):
        for index in next_output[reached].unique().tolist():
            outputs[index] = torch.where((reached & (next_output == index))[:, None], y, outputs[index])

    @staticmethod
    def stack_outputs(outputs: list) -> torch.Tensor:
        return torch.stack(outputs)

    def counts(self, value) -> torch.Tensor:
        return value if self.batched else value[0]
