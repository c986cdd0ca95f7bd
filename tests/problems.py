"""ODEs with known solutions, shared by the solver tests."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.linalg
import torch


@dataclass(frozen=True)
class Problem:
    name: str
    func: Callable  # func(t, y) -> dy/dt
    exact: Callable  # exact(t, t0, y0) -> y(t) as numpy, from y(t0) = y0
    y0: tuple


def _logistic_exact(t, t0, y0):
    y0 = np.asarray(y0, dtype=np.float64)
    return 1.0 / (1.0 + (1.0 / y0 - 1.0) * math.exp(-(t - t0)))


LINEAR_A = np.array([[-1.0, 2.0, 0.0], [-2.0, -1.0, 0.5], [0.0, -0.5, -0.3]])


def _linear_func(t, y):
    a = torch.as_tensor(LINEAR_A, dtype=y.dtype, device=y.device)
    return y @ a.T


def _linear_exact(t, t0, y0):
    return scipy.linalg.expm(LINEAR_A * (t - t0)) @ np.asarray(y0, dtype=np.float64)


def _cos_exact(t, t0, y0):
    return np.asarray(y0, dtype=np.float64) * math.exp(math.sin(t) - math.sin(t0))


PROBLEMS = [
    Problem("logistic", lambda t, y: y * (1 - y), _logistic_exact, (0.2, 0.7)),
    Problem("linear_expm", _linear_func, _linear_exact, (1.0, -0.5, 0.25)),
    # Time-dependent: y' = cos(t) y, y = y0 exp(sin t - sin t0).
    Problem("time_dependent", lambda t, y: torch.cos(t) * y, _cos_exact, (1.0, -2.0)),
]


def exact_path(problem: Problem, times, t0, y0) -> np.ndarray:
    return np.stack([problem.exact(float(t), t0, y0) for t in times])


class Counted:
    """``func`` that counts its calls (``calls``): how many evaluations a solve made."""

    def __init__(self, func):
        self.func, self.calls = func, 0

    def __call__(self, t, y):
        self.calls += 1
        return self.func(t, y)


def van_der_pol_mu2(t, y):
    """Van der Pol at mu = 2, a batch of rows ``(x, v)``: non-stiff, with sharp turns for an adaptive step."""
    return torch.stack([y[..., 1], 2 * (1 - y[..., 0] ** 2) * y[..., 1] - y[..., 0]], -1)
