"""Tableaux of Kvaerno's adaptive ESDIRK methods.

ESDIRK: the first stage is explicit (row 0 of ``a`` is zero, so ``c_0 = 0`` and
``k_0 = f(t, y)``), every later stage has the same diagonal ``gamma``. Stage
equations, with ``Z_i = Y_i - y`` the stage increments and ``k_i`` the stage slopes:

    Z_i = h * sum_j a_ij k_j,    k_i = f(t + c_i h, y + Z_i),    y_next = y + Z_{s-1}

Both methods are stiffly accurate (``b`` is the last row of ``a``, so the result
is the last stage and ``k_{s-1}`` is the next step's ``k_0``) and L-stable. ``a``
is singular here, so there are no ``b A^-1`` output weights as in
``implicit_tableaux.py``. The embedded method has the weights
``b_hat = b - b_error`` (the row above the last, padded with a zero); the local
error estimate is ``err = sum_i b_error[i] * h * k_i = Z_{s-1} - Z_{s-2}``.

KVAERNO3 is the 4-stage 3(2) pair and KVAERNO5 the 7-stage 5(4) pair of
A. Kvaerno, "Singly diagonally implicit Runge-Kutta methods with an explicit
first stage", BIT 44 (2004) 489-502. The 3(2) pair is given there in closed form
in terms of gamma, the root near 0.4358665215 of 6 g^3 - 18 g^2 + 9 g - 1 = 0
(the root that makes R(oo) = 0); the 5(4) pair has gamma = 0.26 and its other
coefficients as the paper's 17-digit decimals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class EsdirkTableau:
    """An ESDIRK method with an embedded error estimator."""

    a: tuple  # s rows of s coefficients, lower triangular, a[0] all zero, a[i][i] == gamma for i >= 1
    b: tuple  # == a[-1] (stiffly accurate)
    b_error: tuple  # b - b_hat: the embedded estimate is err = sum_i b_error[i] * h * k_i
    c: tuple
    order: int
    embedded_order: int
    gamma: float  # the diagonal

    @property
    def stages(self) -> int:
        return len(self.b)

    @property
    def b_hat(self) -> tuple:
        """Weights of the embedded (lower order) method."""
        return tuple(b - e for b, e in zip(self.b, self.b_error))

    @property
    def output_weights(self) -> tuple:
        """``y_next = y + sum_i d_i Z_i``: the last stage, the method being stiffly accurate."""
        return (0.0,) * (self.stages - 1) + (1.0,)


# Root of 6 g^3 - 18 g^2 + 9 g - 1 = 0 in (1/6, 1/2), by the trigonometric formula
# for the cubic's three real roots (the others are ~0.159 and ~2.405).
_G3 = 1 - math.sqrt(2) * math.cos((math.pi + math.acos(2 * math.sqrt(2) / 3)) / 3)
_A31 = (-4 * _G3**2 + 6 * _G3 - 1) / (4 * _G3)
_A32 = (1 - 2 * _G3) / (4 * _G3)
_A41 = (6 * _G3 - 1) / (12 * _G3)
_A42 = -1 / ((24 * _G3 - 12) * _G3)
_A43 = (-6 * _G3**2 + 6 * _G3 - 1) / (6 * _G3 - 3)

# Kvaerno 3(2): 4 stages; the embedded second-order method is the third row.
KVAERNO3 = EsdirkTableau(
    a=((0.0, 0.0, 0.0, 0.0),
       (_G3, _G3, 0.0, 0.0),
       (_A31, _A32, _G3, 0.0),
       (_A41, _A42, _A43, _G3)),
    b=(_A41, _A42, _A43, _G3),
    b_error=(_A41 - _A31, _A42 - _A32, _A43 - _G3, _G3),
    c=(0.0, 2 * _G3, 1.0, 1.0),
    order=3,
    embedded_order=2,
    gamma=_G3,
)

# Kvaerno 5(4): 7 stages; the embedded fourth-order method is the sixth row.
# c_i are the exact decimal row sums (row 5 sums to 1 - 2e-17; c_5 = 1 in the paper).
# b_error is the exact decimal difference of the last two rows.
KVAERNO5 = EsdirkTableau(
    a=((0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
       (0.26, 0.26, 0.0, 0.0, 0.0, 0.0, 0.0),
       (0.13, 0.84033320996790809, 0.26, 0.0, 0.0, 0.0, 0.0),
       (0.22371961478320505, 0.47675532319799699, -0.06470895363112615, 0.26, 0.0, 0.0, 0.0),
       (0.16648564323248321, 0.10450018841591720, 0.03631482272098715, -0.13090704451073998, 0.26, 0.0, 0.0),
       (0.13855640231268224, 0.0, -0.04245337201752043, 0.02446657898003141, 0.61943039072480676, 0.26, 0.0),
       (0.13659751177640291, 0.0, -0.05496908796538376, -0.04118626728321046, 0.62993304899016403,
        0.06962479448202728, 0.26)),
    b=(0.13659751177640291, 0.0, -0.05496908796538376, -0.04118626728321046, 0.62993304899016403,
       0.06962479448202728, 0.26),
    b_error=(-0.00195889053627933, 0.0, -0.01251571594786333, -0.06565284626324187, 0.01050265826535727,
             -0.19037520551797272, 0.26),
    c=(0.0, 0.52, 1.23033320996790809, 0.89576598435007589, 0.43639360985864758, 1.0, 1.0),
    order=5,
    embedded_order=4,
    gamma=0.26,
)


def predictor_weights(tableau: EsdirkTableau, points: int = 3) -> list:
    """Per stage ``i``, ``[(j, weight)]`` predicting its slope ``k_i`` from those of the first ``points`` stages
    (fewer for the early stages) by Lagrange interpolation in ``c``, nodes of equal ``c`` taken once.

    On Robertson, Van der Pol, OREGO and HIRES at rtol 1e-6, kvaerno5 took 7% fewer evaluations in all
    (Robertson 34% fewer) than from the line through ``k_0`` and ``k_{i-1}``, and 4 to 5% fewer than from
    the latest or the nearest three stages. For kvaerno5's stages 1 to 5 these are the weights of
    diffrax's Kvaerno5 predictor.
    """
    c = tableau.c
    weights = [[]]
    for i in range(1, tableau.stages):
        nodes = []
        for j in range(i):
            if len(nodes) < points and all(c[j] != c[m] for m in nodes):
                nodes.append(j)
        weights.append([(j, math.prod((c[i] - c[m]) / (c[j] - c[m]) for m in nodes if m != j)) for j in nodes])
    return weights
