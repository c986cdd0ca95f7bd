"""LU factors and solves of one small matrix through LAPACK (``getrf``/``getrs``), for the host path.

Written against scipy's LAPACK wrappers rather than ``scipy.linalg.lu_factor``: those check their
input and copy it on every call, which on a 3 x 3 system costs ten times the factorization.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import get_lapack_funcs


class LUFactors:
    """``getrf`` of ``matrix``; ``singular`` where a pivot is exactly zero (torch's ``info != 0``)."""

    def __init__(self, matrix: np.ndarray):
        getrf, self._getrs = get_lapack_funcs(("getrf", "getrs"), (matrix,))
        self.lu, self.pivots, info = getrf(matrix)
        self.singular = info != 0

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """``matrix^-1 rhs`` for a vector ``rhs`` (of the matrix's dtype)."""
        solution, _ = self._getrs(self.lu, self.pivots, rhs)
        return solution
