"""Naming the cause of a failed solve when it is a ``func`` that returned nan or inf.

A non-finite derivative shows up in each backend as something else: a nan step size
("step size underflow" in torchdiffeq), a singular Newton matrix (scipy's BDF), an
infinite error norm (torchode). Checking every evaluation would put a device sync in
every method's hot loop, so instead a solve that failed is run once more, without a
graph, with each evaluation of ``func`` checked; the first one that returns nan or inf
for a finite state is named. Failures the solver knows to be finite
(``SolverError.finite``: an exhausted budget, an underflow of a finite step size,
Newton iterations that did not converge) are not re-run: they can be long, and have
nothing to do with nan.
"""

from __future__ import annotations

import math

import torch

from .errors import SolverError
from .validation import all_finite


class _NonFiniteDerivative(Exception):
    # Deliberately not a RuntimeError: backends that translate RuntimeErrors let it through.
    def __init__(self, t: float):
        super().__init__(t)
        self.t = t


class _CheckedField:
    """``func``, raising ``_NonFiniteDerivative`` at the first non-finite output for a finite state."""

    def __init__(self, func):
        self.func = func

    def __call__(self, t, y):
        dy = self.func(t, y)
        if isinstance(dy, torch.Tensor) and dy.shape == y.shape and not all_finite(dy) and all_finite(y):
            raise _NonFiniteDerivative(_time_of_first_bad_row(t, dy))
        return dy


def _time_of_first_bad_row(t, dy: torch.Tensor) -> float:
    if isinstance(t, torch.Tensor) and t.ndim == dy.ndim and t.numel() > 1:
        # Times shaped to broadcast against the state (per-row times, or several stages in one call).
        bad = ~torch.isfinite(dy.detach())
        return float(t.detach().expand(dy.shape)[bad][0])
    times = t.detach().reshape(-1) if isinstance(t, torch.Tensor) else torch.tensor([float(t)])
    if times.numel() > 1 and dy.ndim >= 1 and times.numel() == dy.shape[0]:
        # Per-row times (per-sample methods): the time of the first row that went bad.
        bad = ~torch.isfinite(dy.detach()).reshape(dy.shape[0], -1).all(dim=1)
        return float(times[int(bad.nonzero()[0])])
    return float(times[0])


def explained(error: SolverError, integrate, func, y0: torch.Tensor, t: torch.Tensor, config) -> SolverError:
    """``error``, or a SolverError naming the evaluation of ``func`` that returned nan or inf."""
    if error.finite:
        return error
    try:
        with torch.no_grad():
            integrate(_CheckedField(func), y0.detach(), t.detach(), config)
    except _NonFiniteDerivative as found:
        reached = error.t if error.t is not None and math.isfinite(error.t) else found.t
        better = SolverError(error.method, reached,
                             f"func returned a non-finite value (nan or inf) at t={found.t:.10g} for a finite "
                             f"state y; the vector field must return finite derivatives (what {error.method} "
                             f"reported: {error.cause})")
        return better
    except Exception:  # the re-run failed otherwise: the original error stands
        pass
    return error
