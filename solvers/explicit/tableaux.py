"""Butcher tableaux of the in-house explicit Runge-Kutta methods.

A method is data: stage nodes ``c``, the strictly lower-triangular stage matrix
``a`` and the solution weights ``b``. One stepper (``runge_kutta.py``) runs them
all. To add a method, write its tableau and register it with
``node_rl.solvers.register(name, tableau=...)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction


@dataclass(frozen=True)
class ButcherTableau:
    """An explicit Runge-Kutta method of ``len(b)`` stages.

    Attributes:
        c: stage times as fractions of the step.
        a: rows of stage coefficients; row i has i entries (row 0 is empty).
        b: weights combining the stages into the step's result.
        order: order of accuracy of the method.
    """

    c: tuple
    a: tuple
    b: tuple
    order: int

    def __post_init__(self):
        stages = len(self.b)
        if stages == 0:
            raise ValueError("a Butcher tableau needs at least one stage (b is empty)")
        if len(self.c) != stages or len(self.a) != stages:
            raise ValueError(
                f"tableau sizes disagree: len(c)={len(self.c)}, len(a)={len(self.a)}, len(b)={stages}; "
                "all must equal the stage count"
            )
        for i, row in enumerate(self.a):
            if len(row) != i:
                raise ValueError(f"explicit tableau row a[{i}] must have {i} entries, has {len(row)}")
            # Consistency (row sums equal the node) is what makes time-dependent fields come out right.
            if abs(float(sum(row)) - float(self.c[i])) > 1e-12:
                raise ValueError(f"tableau row a[{i}] sums to {float(sum(row))}, but c[{i}] = {float(self.c[i])}")
        if abs(float(sum(self.b)) - 1.0) > 1e-12:
            raise ValueError(f"tableau weights b sum to {float(sum(self.b))}; a consistent method needs 1")
        if self.order < 1:
            raise ValueError(f"order must be a positive integer, got {self.order}")

    @property
    def stages(self) -> int:
        return len(self.b)


_F = Fraction

EULER = ButcherTableau(c=(0,), a=((),), b=(1,), order=1)

# Explicit midpoint: one Euler half step, then the slope there over the whole step.
MIDPOINT = ButcherTableau(c=(0, _F(1, 2)), a=((), (_F(1, 2),)), b=(0, 1), order=2)

# Classical RK4 (the paper's eq. 12-16).
RK4 = ButcherTableau(
    c=(0, _F(1, 2), _F(1, 2), 1),
    a=((), (_F(1, 2),), (0, _F(1, 2)), (0, 0, 1)),
    b=(_F(1, 6), _F(1, 3), _F(1, 3), _F(1, 6)),
    order=4,
)

# Kutta's 3/8 rule: fourth order like RK4, with nodes at thirds. torchdiffeq's "rk4" is this method, not the
# classical one (its rk4_alt_step_func), so a torchdiffeq-compatible "rk4" needs it.
RK4_THREE_EIGHTHS = ButcherTableau(
    c=(0, _F(1, 3), _F(2, 3), 1),
    a=((), (_F(1, 3),), (_F(-1, 3), 1), (1, -1, 1)),
    b=(_F(1, 8), _F(3, 8), _F(3, 8), _F(1, 8)),
    order=4,
)

# Heun's second- and third-order methods, as torchdiffeq's "heun2" and "heun3" step.
HEUN2 = ButcherTableau(c=(0, 1), a=((), (1,)), b=(_F(1, 2), _F(1, 2)), order=2)
HEUN3 = ButcherTableau(
    c=(0, _F(1, 3), _F(2, 3)),
    a=((), (_F(1, 3),), (0, _F(2, 3))),
    b=(_F(1, 4), 0, _F(3, 4)),
    order=3,
)
