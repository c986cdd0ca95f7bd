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

from .linear_solve import BatchedInverse
from .newton import iteration_matrix, masked_update
from .radau_algebra import GAMMA

FUSED_MAX_DIM = 8


class FusedNewtonMatrix:
    """The matrices of one factorization, for the steps ``h`` (``(B,)``) and the rows' Jacobians ``J``; ``real``
    solves with ``gamma I - h J`` (the error estimate's)."""

    def __init__(self, a: torch.Tensor, jacobian: torch.Tensor, h: torch.Tensor):
        dim = jacobian.shape[-1]
        identity = torch.eye(dim, dtype=jacobian.dtype, device=jacobian.device)
        inverse, info = torch.linalg.inv_ex(iteration_matrix(a, jacobian, h))  # M^-1
        self.real = BatchedInverse(GAMMA * identity - h.to(jacobian.dtype)[:, None, None] * jacobian)
        self.singular = (info != 0) | self.real.singular
        self.matrix = torch.cat([inverse @ torch.kron(a, identity), -inverse], dim=2)  # (B, 3D, 6D)


class FusedIteration:
    """One attempt's Newton iterate ``Z`` as ``(B, 3D)``, stage by stage (``radau.SplitIteration``'s interface)."""

    def __init__(self, matrix: FusedNewtonMatrix, z, scale):
        self.matrix = matrix
        self.rows, self.dim = z.shape[1], z.shape[2]
        self.z = z.transpose(0, 1).reshape(self.rows, 3 * self.dim)
        self.scale = scale.repeat(1, 3)  # (B, 3D), as the stages lie

    @staticmethod
    def stage_times(times: list):
        return torch.stack(times)

    def stages(self):
        """``(3, B, D)``, as ``f`` is evaluated."""
        return self.z.view(self.rows, 3, self.dim).transpose(0, 1)

    def correct(self, h_slopes):
        """``dZ`` from ``h F`` (``(3, B, D)``) and ``Z``; its norm per row, scaled."""
        h_slopes = h_slopes.transpose(0, 1).reshape(self.rows, 3 * self.dim)
        self.dz = (self.matrix.matrix @ torch.cat([h_slopes, self.z], dim=1).unsqueeze(-1)).squeeze(-1)
        return torch.linalg.vector_norm(self.dz / self.scale, dim=1)

    def take(self, update):
        self.z = masked_update(update, self.z + self.dz, self.z)

    def increments(self):
        return self.z.view(self.rows, 3, self.dim)
