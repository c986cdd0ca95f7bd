"""The per-row arithmetic both adaptive families' loops and controllers are written over, in its two forms.

A loop or a controller written once over ``ops`` runs on either:

- ``FloatArithmetic``: one row, each per-row value a Python float, int or bool (or a NumPy scalar).
  A single small row makes each torch op cost microseconds of dispatch for a few flops; Python floats
  cost tens of nanoseconds. Its helpers round as torch does, so that the two forms take the same
  steps: ``nan`` propagates through ``minimum`` and ``clamp``, ``0 ** -x`` is inf, a Python scalar
  over a tensor is the scalar times the reciprocal, and division by zero gives inf or nan rather
  than raising (both sides of a ``where`` are computed, as torch computes them).
- ``TensorArithmetic``: ``(B,)`` tensors, every row with its own values; ``where`` picks per row
  (its operators and reductions are ``ArrayArithmetic``'s, which NumPy arrays share).

Each family extends them with what its loop needs besides (``implicit/row_ops``,
``explicit/step_control``).
"""

from __future__ import annotations

import math
import operator
from contextlib import nullcontext

import numpy as np
import torch


def nan_min(a: float, b: float) -> float:
    """``min`` that returns nan when either is nan, as ``torch.minimum`` and ``clamp(max=)`` do."""
    return math.nan if a != a or b != b else min(a, b)


def nan_max(a: float, b: float) -> float:
    return math.nan if a != a or b != b else max(a, b)


def power(base: float, exponent: float) -> float:
    """``base ** exponent`` as torch computes it for ``base >= 0``: ``0 ** -x`` is inf and an overflow is
    inf, not an error."""
    if base == 0 and exponent < 0:
        return math.inf
    try:
        return base ** exponent
    except OverflowError:
        return math.inf


def divide(numerator: float, denominator: float) -> float:
    """``numerator / denominator`` as IEEE (and torch) divide: by zero, inf with the numerator's sign, or nan."""
    if denominator == 0:
        if numerator == 0 or numerator != numerator:
            return math.nan
        return math.copysign(math.inf, numerator) * math.copysign(1.0, denominator)
    return numerator / denominator


def scalar_over(numerator: float, denominator: float) -> float:
    """``numerator / denominator`` as torch rounds a Python scalar over a tensor: times the reciprocal."""
    return numerator * divide(1.0, denominator)


class FloatArithmetic:
    """One row: Python floats, ints and bools (or NumPy scalars) per row."""

    rows = 1

    where = staticmethod(lambda condition, a, b: a if condition else b)
    any = all = staticmethod(bool)
    not_ = staticmethod(operator.not_)
    abs = staticmethod(abs)
    isnan = staticmethod(math.isnan)
    isfinite = staticmethod(math.isfinite)
    minimum = clamp_max = staticmethod(nan_min)
    maximum = clamp_min = staticmethod(nan_max)
    power = staticmethod(power)
    divide = staticmethod(divide)
    scalar_over = staticmethod(scalar_over)

    @staticmethod
    def full_like(like, value):
        """``value`` as a per-row value of ``like``'s type (a NumPy scalar stays one, of its dtype)."""
        return type(like)(value)

    @staticmethod
    def first(mask) -> int:
        return 0

    @staticmethod
    def at(value, row):
        return value

    @staticmethod
    def count(mask) -> int:
        return int(mask)

    @staticmethod
    def errors_ignored():
        """nan and inf are found and reported by the loops' tests, as on torch: NumPy must not warn."""
        return np.errstate(all="ignore")


class ArrayArithmetic:
    """``(B,)`` arrays, torch's or NumPy's: the operators and reductions both have."""

    not_ = staticmethod(operator.invert)
    divide = staticmethod(operator.truediv)
    power = staticmethod(operator.pow)

    @staticmethod
    def any(mask) -> bool:
        return bool(mask.any())

    @staticmethod
    def all(mask) -> bool:
        return bool(mask.all())


class TensorArithmetic(ArrayArithmetic):
    """A batch: ``(B,)`` tensors per row."""

    where = staticmethod(torch.where)
    isfinite = staticmethod(torch.isfinite)
    isnan = staticmethod(torch.isnan)
    minimum = staticmethod(torch.minimum)
    maximum = staticmethod(torch.maximum)
    abs = staticmethod(torch.abs)
    scalar_over = staticmethod(operator.truediv)  # torch's own rounding of a scalar over a tensor

    @staticmethod
    def clamp_max(value, bound):
        return torch.clamp(value, max=bound)

    @staticmethod
    def clamp_min(value, bound):
        return torch.clamp(value, min=bound)

    @staticmethod
    def full_like(like, value):
        return torch.full_like(like, value)

    @staticmethod
    def first(mask) -> int:
        return int(mask.nonzero()[0])

    @staticmethod
    def at(value, row):
        return value[row]

    @staticmethod
    def count(mask) -> int:
        return int(mask.sum())

    @staticmethod
    def errors_ignored():
        return nullcontext()
