"""Tableaux of the in-house implicit Runge-Kutta methods.

Stage equations, with ``Z_i = Y_i - y`` the stage increments:

    Z_i = h * sum_j a_ij f(t + c_j h, y + Z_j),        y_next = y + sum_i d_i Z_i

where ``d = b A^-1`` (``A`` is invertible for all of these); for the stiffly
accurate methods (``b`` equal to the last row of ``A``) that is ``y + Z_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ImplicitTableau:
    """An implicit Runge-Kutta method with an invertible stage matrix ``a``."""

    a: tuple  # s rows of s coefficients
    b: tuple
    c: tuple
    order: int

    @property
    def stages(self) -> int:
        return len(self.b)

    @property
    def output_weights(self) -> tuple:
        """``d = b A^-1``: the step's result as a combination of the stage increments."""
        return tuple(np.linalg.solve(np.array(self.a, dtype=float).T, np.array(self.b, dtype=float)))


BACKWARD_EULER = ImplicitTableau(a=((1.0,),), b=(1.0,), c=(1.0,), order=1)

# A-stable, symmetric, second order; not L-stable (stiff modes flip sign instead of decaying).
IMPLICIT_MIDPOINT = ImplicitTableau(a=((0.5,),), b=(1.0,), c=(0.5,), order=2)

_S6 = math.sqrt(6.0)
# Radau IIA, three stages, order 5, L-stable and stiffly accurate (Hairer & Wanner, Solving ODEs II, IV.5).
RADAU_IIA_5 = ImplicitTableau(
    a=(((88 - 7 * _S6) / 360, (296 - 169 * _S6) / 1800, (-2 + 3 * _S6) / 225),
       ((296 + 169 * _S6) / 1800, (88 + 7 * _S6) / 360, (-2 - 3 * _S6) / 225),
       ((16 - _S6) / 36, (16 + _S6) / 36, 1 / 9)),
    b=((16 - _S6) / 36, (16 + _S6) / 36, 1 / 9),
    c=((4 - _S6) / 10, (4 + _S6) / 10, 1.0),
    order=5,
)
# Its embedded error estimate (Hairer & Wanner IV.8): err = (gamma I - h J)^-1 (h f(y) + sum_i e_i Z_i),
# with gamma the real eigenvalue of A^-1.
RADAU_ERROR_WEIGHTS = ((-13 - 7 * _S6) / 3, (-13 + 7 * _S6) / 3, -1 / 3)
RADAU_GAMMA = 3 + 3 ** (2 / 3) - 3 ** (1 / 3)
