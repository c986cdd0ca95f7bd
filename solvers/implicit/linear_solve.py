"""The linear solves behind the implicit methods' stage kernels, one interface for both paths.

Each factors one matrix per row when made and answers ``solve(rhs)`` (``matrix^-1 rhs``) and
``singular`` (where a pivot is exactly zero: torch's ``info != 0``):

- ``HostLU``: one small matrix through LAPACK (``getrf``/``getrs``), for the host path. Written
  against scipy's LAPACK wrappers rather than ``scipy.linalg.lu_factor``: those check their input
  and copy it on every call, which on a 3 x 3 system costs ten times the factorization;
- ``BatchedLU``: ``(B, n, n)`` through torch's LU, for batches;
- ``BatchedInverse``: ``(B, n, n)`` inverted once, for the small rows where one batched product per
  solve costs less than ``lu_solve``'s dispatch (radau5's fused iteration, ``radau_fused.py``).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.linalg import get_lapack_funcs


class HostLU:
    def __init__(self, matrix: np.ndarray):
        getrf, self._getrs = get_lapack_funcs(("getrf", "getrs"), (matrix,))
        self.lu, self.pivots, info = getrf(matrix)
        self.singular = info != 0

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """For a vector ``rhs`` of the matrix's dtype."""
        solution, _ = self._getrs(self.lu, self.pivots, rhs)
        return solution


class BatchedLU:
    def __init__(self, matrix: torch.Tensor):
        self.lu, self.pivots, info = torch.linalg.lu_factor_ex(matrix)
        self.singular = info != 0

    def solve(self, rhs: torch.Tensor) -> torch.Tensor:
        """For ``(B, n)`` right-hand sides."""
        return torch.linalg.lu_solve(self.lu, self.pivots, rhs.unsqueeze(-1)).squeeze(-1)


class BatchedInverse:
    def __init__(self, matrix: torch.Tensor):
        self.inverse, info = torch.linalg.inv_ex(matrix)
        self.singular = info != 0

    def solve(self, rhs: torch.Tensor) -> torch.Tensor:
        return (self.inverse @ rhs.unsqueeze(-1)).squeeze(-1)
