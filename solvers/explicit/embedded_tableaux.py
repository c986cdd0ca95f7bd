"""Embedded explicit Runge-Kutta pairs for the in-house adaptive stepper (``adaptive_rk``).

A pair is a Butcher tableau (``c``, ``a``, ``b``) plus the weights of its error estimate
``e = b - b_hat`` (the difference from the embedded lower-order solution) and its dense
output: polynomials ``w_i(theta)`` such that, inside an accepted step from ``t0`` of size
``h``, ``y(t0 + theta h) = y0 + h sum_i w_i(theta) k_i`` for ``theta`` in ``[0, 1]``.

All three pairs here are FSAL (first same as last): the last stage is evaluated at the
step's result, so it is the next step's first stage, and each step costs ``stages - 1``
evaluations of ``func``.

Dense output: dopri5 uses the quartic torchdiffeq 0.2.5 fits through ``y0``, ``y1``, ``f0``,
``f1`` and the midpoint of Shampine's continuous extension, so that ``node_rl.odeint``
interpolates as torchdiffeq does: its ``midpoint`` weights are kept, for the stepper to fit and
evaluate the quartic in torchdiffeq's own arithmetic; that quartic is also linear in the stages,
which is what ``quartic_fit`` works out (for the per-row stepper). tsit5 uses Tsitouras' own
interpolant. bosh3 has none of its own: it uses the cubic Hermite through ``y0``, ``y1``, ``f0``,
``f1`` (third order), where torchdiffeq fits its quartic through a second-order midpoint
(``y0 + h k_1 / 2``), whose error between steps is of order h^3 globally; the steps are the same
either way.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from typing import Optional

import numpy as np

from .tableaux import ButcherTableau

_F = Fraction


def torchdiffeq_differences(b: tuple, b_hat: tuple) -> tuple:
    """The error weights ``b - b_hat`` as torchdiffeq's tableaux compute them: each weight rounded to a
    float64 first, then subtracted (``35 / 384 - 1951 / 21600``). The exact difference of the fractions can
    round to another last bit; in float32 at tight tolerances the error estimate is mostly rounding, and a
    last bit of its weights is enough to move a step."""
    return tuple(float(w) - float(w_hat) for w, w_hat in zip(b, b_hat))


@dataclass(frozen=True)
class EmbeddedTableau:
    """An FSAL explicit Runge-Kutta pair with dense output.

    Attributes:
        tableau: the method itself (``b`` equals the last row of ``a``: FSAL).
        error: ``b - b_hat``, one weight per stage: ``h sum_i error_i k_i`` estimates the local error.
        dense: per stage, the coefficients of ``w_i(theta)`` for ``theta**1 .. theta**P``.
        order: the order the step-size controller uses (torchdiffeq's: 5 for dopri5, 3 for bosh3).
        midpoint: for a dense output that is torchdiffeq's quartic, the stage weights of its midpoint
            (``y_mid = y0 + h sum_i midpoint_i k_i``), so that the stepper can fit the quartic as
            torchdiffeq does and round as it does; None where the dense output is another polynomial.
    """

    tableau: ButcherTableau
    error: tuple
    dense: tuple
    order: int
    midpoint: Optional[tuple] = None

    def __post_init__(self):
        stages = self.tableau.stages
        if tuple(self.tableau.a[-1]) + (0,) != tuple(self.tableau.b) or self.tableau.c[-1] != 1:
            raise ValueError("an embedded pair here must be FSAL: b equals the last row of a, and c[-1] = 1")
        if len(self.error) != stages or len(self.dense) != stages:
            raise ValueError(f"error and dense need one entry per stage ({stages})")
        if self.midpoint is not None and self.dense != quartic_fit(self.tableau.b, self.midpoint):
            raise ValueError("a pair with midpoint weights interpolates with the quartic through them (quartic_fit)")
        if abs(float(sum(self.error))) > 1e-12:
            raise ValueError("error weights (b - b_hat) must sum to 0")
        at_one = [sum(float(w) for w in row) for row in self.dense]
        if any(abs(value - float(b)) > 1e-9 for value, b in zip(at_one, self.tableau.b)):
            raise ValueError("the dense output must reach the step's result at theta = 1")

    @property
    def stages(self) -> int:
        return self.tableau.stages


def quartic_fit(b: tuple, mid: tuple) -> tuple:
    """torchdiffeq's quartic through ``y0, y1, y_mid, f0, f1`` as stage weights ``w_i(theta)``.

    With ``y1 = y0 + h B``, ``y_mid = y0 + h M`` (``B = sum b_i k_i``, ``M = sum m_i k_i``),
    ``f0 = k_0`` and ``f1 = k_last`` (FSAL), torchdiffeq's coefficients
    ``[y0, h f0, c, b, a]`` are ``y0`` plus ``h`` times a combination of the stages:
    ``c = f1 - 4 f0 - 5 B + 16 M``, ``b = 5 f0 - 3 f1 + 14 B - 32 M``, ``a = 2 (f1 - f0) - 8 B + 16 M``.
    """
    last = len(b) - 1
    rows = []
    for i, (b_i, m_i) in enumerate(zip(b, mid)):
        f0, f1 = (1 if i == 0 else 0), (1 if i == last else 0)
        rows.append((f0,
                     f1 - 4 * f0 - 5 * b_i + 16 * m_i,
                     5 * f0 - 3 * f1 + 14 * b_i - 32 * m_i,
                     2 * (f1 - f0) - 8 * b_i + 16 * m_i))
    return tuple(rows)


# Dormand-Prince 5(4), as torchdiffeq's dopri5 (Shampine's midpoint for the dense output).
_DOPRI5_B = (_F(35, 384), 0, _F(500, 1113), _F(125, 192), _F(-2187, 6784), _F(11, 84), 0)
# torchdiffeq's embedded fourth-order weights (Shampine's), not Dormand and Prince's 5179/57600 ... 1/40: the
# error estimate, and so every step, must be torchdiffeq's.
_DOPRI5_B_HAT = (_F(1951, 21600), 0, _F(22642, 50085), _F(451, 720), _F(-12231, 42400), _F(649, 6300), _F(1, 60))
_DOPRI5_MID = (_F(6025192743, 30085553152) / 2, 0, _F(51252292925, 65400821598) / 2,
               _F(-2691868925, 45128329728) / 2, _F(187940372067, 1594534317056) / 2,
               _F(-1776094331, 19743644256) / 2, _F(11237099, 235043384) / 2)
DOPRI5 = EmbeddedTableau(
    tableau=ButcherTableau(
        c=(0, _F(1, 5), _F(3, 10), _F(4, 5), _F(8, 9), 1, 1),
        a=((), (_F(1, 5),), (_F(3, 40), _F(9, 40)), (_F(44, 45), _F(-56, 15), _F(32, 9)),
           (_F(19372, 6561), _F(-25360, 2187), _F(64448, 6561), _F(-212, 729)),
           (_F(9017, 3168), _F(-355, 33), _F(46732, 5247), _F(49, 176), _F(-5103, 18656)),
           _DOPRI5_B[:6]),
        b=_DOPRI5_B, order=5),
    error=torchdiffeq_differences(_DOPRI5_B, _DOPRI5_B_HAT),
    dense=quartic_fit(_DOPRI5_B, _DOPRI5_MID),
    order=5,
    midpoint=_DOPRI5_MID,
)

def cubic_hermite(b: tuple) -> tuple:
    """The cubic Hermite through ``y0``, ``y1 = y0 + h B``, ``f0 = k_0`` and ``f1 = k_last`` as stage weights:
    ``p(theta) = y0 + h (f0 theta + (3 B - 2 f0 - f1) theta^2 + (f0 + f1 - 2 B) theta^3)``."""
    last = len(b) - 1
    rows = []
    for i, b_i in enumerate(b):
        f0, f1 = (1 if i == 0 else 0), (1 if i == last else 0)
        rows.append((f0, 3 * b_i - 2 * f0 - f1, f0 + f1 - 2 * b_i))
    return tuple(rows)


# Bogacki-Shampine 3(2), stepping as torchdiffeq's bosh3; its dense output is the cubic Hermite.
_BOSH3_B = (_F(2, 9), _F(1, 3), _F(4, 9), 0)
BOSH3 = EmbeddedTableau(
    tableau=ButcherTableau(c=(0, _F(1, 2), _F(3, 4), 1),
                           a=((), (_F(1, 2),), (0, _F(3, 4)), _BOSH3_B[:3]), b=_BOSH3_B, order=3),
    error=torchdiffeq_differences(_BOSH3_B, (_F(7, 24), _F(1, 4), _F(1, 3), _F(1, 8))),
    dense=cubic_hermite(_BOSH3_B),
    order=3,
)


def _tsitouras_dense() -> tuple:
    """Tsitouras' interpolant (2011, section 3): ``w_i(theta)`` as products of the paper's factors,
    expanded to coefficients of ``theta**1 .. theta**4``."""
    poly = np.polynomial.Polynomial
    theta = poly([0, 1])
    factors = [
        -1.0530884977290216 * theta * (theta - 1.3299890189751412)
        * (theta ** 2 - 1.4364028541716351 * theta + 0.7139816917074209),
        0.1017 * theta ** 2 * (theta ** 2 - 2.1966568338249754 * theta + 1.2949852507374631),
        2.490627285651252793 * theta ** 2 * (theta ** 2 - 2.38535645472061657 * theta + 1.57803468208092486),
        -16.54810288924490272 * (theta - 1.21712927295533244) * (theta - 0.61620406037800089) * theta ** 2,
        47.37952196281928122 * (theta - 1.203071208372362603) * (theta - 0.658047292653547382) * theta ** 2,
        -34.87065786149660974 * (theta - 1.2) * (theta - 0.666666666666666667) * theta ** 2,
        2.5 * (theta - 1) * (theta - 0.6) * theta ** 2,
    ]
    return tuple(tuple(float(x) for x in np.pad(w.coef, (0, 5))[1:5]) for w in factors)


# Tsitouras 5(4) (2011), with the sign of the last error weight corrected (OrdinaryDiffEq.jl issue 1654).
_TSIT5_B = (0.09646076681806523, 0.01, 0.4798896504144996, 1.379008574103742, -3.290069515436081,
            2.324710524099774, 0)
TSIT5 = EmbeddedTableau(
    tableau=ButcherTableau(
        c=(0, 0.161, 0.327, 0.9, 0.9800255409045097, 1, 1),
        a=((), (0.161,), (-0.008480655492356989, 0.335480655492357),
           (2.8971530571054935, -6.359448489975075, 4.3622954328695815),
           (5.325864828439257, -11.748883564062828, 7.4955393428898365, -0.09249506636175525),
           (5.86145544294642, -12.92096931784711, 8.159367898576159, -0.071584973281401, -0.02826905039406838),
           _TSIT5_B[:6]),
        b=_TSIT5_B, order=5),
    error=(0.00178001105222577714, 0.0008164344596567469, -0.007880878010261995, 0.1447110071732629,
           -0.5823571654525552, 0.45808210592918697, -1 / 66),
    dense=_tsitouras_dense(),
    order=5,
)
