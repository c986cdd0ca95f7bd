"""radau5's Newton iteration for a batch of small rows as one matrix product per iteration.

The split form (``radau.py``) solves one real and one complex ``D x D`` system per iteration and moves
between ``Z`` and ``W = T^-1 Z`` around them: on a batch of 2- or 3-component rows that is some twenty
tensor ops per iteration, each costing more in dispatch than its arithmetic. The simplified Newton
correction is linear in ``(h F, Z)``:

    dZ = M^-1 (h (A (x) I) F - Z),    M = I - h (A (x) J),

so with ``M^-1`` made once per factorization, ``[M^-1 (A (x) I), -M^-1]`` (``(B, 3D, 6D)``) gives every
iteration's correction in one batched product. It is the split form's iteration (``M`` is similar to
the block-diagonal real form of its two systems), rounded otherwise: a few ulps of the correction, which
Newton's iteration does not notice; the batch-equals-solo tests hold the rows to their single solves,
which take the split form. The error estimate's ``(gamma I - h J)^-1`` is inverted beside it.

For rows of up to ``FUSED_MAX_DIM`` components: inverting ``3D x 3D`` costs ``(3D)^3`` against the split
form's two ``D^3`` LUs, which stops paying for larger rows.
"""

from __future__ import annotations

import torch

from .newton import iteration_matrix
from .radau_algebra import GAMMA

FUSED_MAX_DIM = 8


class FusedNewtonMatrix:
    """The matrices of one factorization, for the steps ``h`` (``(B,)``) and the rows' Jacobians ``J``."""

    def __init__(self, a: torch.Tensor, jacobian: torch.Tensor, h: torch.Tensor):
        dim = jacobian.shape[-1]
        identity = torch.eye(dim, dtype=jacobian.dtype, device=jacobian.device)
        inverse, info = torch.linalg.inv_ex(iteration_matrix(a, jacobian, h))  # M^-1
        self.real_inverse, real_info = torch.linalg.inv_ex(
            GAMMA * identity - h.to(jacobian.dtype)[:, None, None] * jacobian)
        self.singular = (info != 0) | (real_info != 0)
        self.matrix = torch.cat([inverse @ torch.kron(a, identity), -inverse], dim=2)  # (B, 3D, 6D)

    def correction(self, h_slopes: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """``dZ`` (``(B, 3D)``, stage by stage) from ``h F`` and ``Z`` in that layout."""
        return (self.matrix @ torch.cat([h_slopes, z], dim=1).unsqueeze(-1)).squeeze(-1)

    def solve_real(self, rhs: torch.Tensor) -> torch.Tensor:
        """``(gamma I - h J)^-1 rhs`` for ``(B, D)``."""
        return (self.real_inverse @ rhs.unsqueeze(-1)).squeeze(-1)
