"""Stiff test problems of Hairer & Wanner (Solving ODEs II) and the IVP test set of Mazzia and
Magherini, each as a torch field (working on ``y[..., k]``, so also batched), a numpy field and
analytic Jacobians (numpy and torch), for ``python -m node_rl.bench stiff`` and the tests."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch


def robertson(t, y):
    y1, y2, y3 = y[..., 0], y[..., 1], y[..., 2]
    return torch.stack([-0.04 * y1 + 1e4 * y2 * y3, 0.04 * y1 - 1e4 * y2 * y3 - 3e7 * y2 ** 2, 3e7 * y2 ** 2], dim=-1)


def robertson_numpy(t, y):
    return [-0.04 * y[0] + 1e4 * y[1] * y[2], 0.04 * y[0] - 1e4 * y[1] * y[2] - 3e7 * y[1] ** 2, 3e7 * y[1] ** 2]


def robertson_jacobian(t, y):
    return [[-0.04, 1e4 * y[2], 1e4 * y[1]], [0.04, -1e4 * y[2] - 6e7 * y[1], -1e4 * y[1]], [0.0, 6e7 * y[1], 0.0]]


def van_der_pol(mu):
    """y1' = y2, y2' = mu (1 - y1^2) y2 - y1; ``mu`` may be a tensor with one value per batch row."""
    def field(t, y):
        return torch.stack([y[..., 1], mu * (1 - y[..., 0] ** 2) * y[..., 1] - y[..., 0]], dim=-1)
    return field


def van_der_pol_numpy(mu):
    """``(field, jacobian)`` of one problem, for scipy."""
    def field(t, y):
        return [y[1], mu * (1 - y[0] ** 2) * y[1] - y[0]]

    def jacobian(t, y):
        return [[0.0, 1.0], [-2 * mu * y[0] * y[1] - 1, mu * (1 - y[0] ** 2)]]
    return field, jacobian


def orego(t, y):
    """The Oregonator (Field & Noyes), y0 = (1, 2, 3) on [0, 360]."""
    y1, y2, y3 = y[..., 0], y[..., 1], y[..., 2]
    return torch.stack([77.27 * (y2 + y1 * (1 - 8.375e-6 * y1 - y2)), (y3 - (1 + y1) * y2) / 77.27,
                        0.161 * (y1 - y3)], dim=-1)


def orego_numpy(t, y):
    return [77.27 * (y[1] + y[0] * (1 - 8.375e-6 * y[0] - y[1])), (y[2] - (1 + y[0]) * y[1]) / 77.27,
            0.161 * (y[0] - y[2])]


def orego_jacobian(t, y):
    return [[77.27 * (1 - 2 * 8.375e-6 * y[0] - y[1]), 77.27 * (1 - y[0]), 0.0],
            [-y[1] / 77.27, -(1 + y[0]) / 77.27, 1 / 77.27],
            [0.161, 0.0, -0.161]]


def torch_jacobian(numpy_jacobian: Callable) -> Callable:
    """An ``options["jac"]`` for one (unbatched) problem from its numpy Jacobian's formula."""
    def jac(t, y):
        return torch.tensor(numpy_jacobian(t, y.tolist()), dtype=y.dtype, device=y.device)
    return jac


@dataclass(frozen=True)
class StiffProblem:
    name: str
    field: Callable  # torch
    field_numpy: Callable
    jacobian_numpy: Callable
    y0: tuple
    end: float
    atol: float  # the benchmark's (rtol is 1e-6 throughout)


def problems() -> list[StiffProblem]:
    van_der_pol_1000 = van_der_pol_numpy(1000.0)
    return [
        StiffProblem("Robertson [0, 1e5]", robertson, robertson_numpy, robertson_jacobian, (1.0, 0.0, 0.0), 1e5,
                     1e-10),
        StiffProblem("Van der Pol mu=1000 [0, 2000]", van_der_pol(1000.0), *van_der_pol_1000, (2.0, 0.0), 2000.0,
                     1e-6),
        StiffProblem("OREGO [0, 360]", orego, orego_numpy, orego_jacobian, (1.0, 2.0, 3.0), 360.0, 1e-6),
    ]
