"""``func`` and its Jacobians seen from the host path: NumPy arrays in, NumPy arrays out."""

from __future__ import annotations

import numpy as np
import torch


class HostProblem:
    """One row of ``setup``'s field as functions of a float time and a ``(D,)`` NumPy state.

    The state goes to ``func`` as a torch view of the NumPy array (no copy); the host path never
    writes into an array it has handed out, so ``func`` may keep what it is given.
    """

    def __init__(self, setup):  # a method.ImplicitSetup (method.py sits above the row arithmetic that builds this)
        self.field, self.jacobian_source = setup.field, setup.jacobian
        self.dim = setup.rows.shape[1]

    @staticmethod
    def time(t: float) -> torch.Tensor:
        """``t`` as the solver's time tensors are (``(1,)`` float64), for the Jacobians."""
        return torch.full((1,), t, dtype=torch.float64)  # (torch.tensor([t]) costs 2.5x as much)

    def user_time(self, t: float) -> torch.Tensor:
        """``t`` as ``func`` takes it: made once per stage and reused through its Newton iterations."""
        return self.field.one_row_time(t)

    def __call__(self, t, y: np.ndarray) -> np.ndarray:
        """``f(t, y)``; ``t`` a float or a ``user_time``."""
        t_user = t if isinstance(t, torch.Tensor) else self.field.one_row_time(t)
        # Copied out: func may hand back a buffer of its own that it writes again later.
        return self.field.call_one_row(t_user, torch.from_numpy(y)).detach().numpy().copy()

    @staticmethod
    def stage_times(times: list) -> torch.Tensor:
        """The ``(k, 1)`` time tensor of ``many``, made once per attempt."""
        return torch.from_numpy(np.array(times)).view(-1, 1)

    def many(self, times: torch.Tensor, states: np.ndarray) -> np.ndarray:
        """``(k, D)``: ``f`` at ``times[j]`` (``stage_times``) and ``states[j]``, in one call where ``func``
        broadcasts over a leading dimension."""
        values = self.field.evaluate_many(times, torch.from_numpy(states).view(states.shape[0], 1, -1))
        return values.detach().numpy().reshape(states.shape).copy()

    def jacobian(self, t: float, y: np.ndarray) -> np.ndarray:
        return self.jacobian_source(self.time(t), torch.from_numpy(y).view(1, -1)).detach().numpy()[0].copy()
