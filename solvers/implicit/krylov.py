"""Batched GMRES: ``A x = b`` for a batch of independent ``D``-dimensional systems, each row with
its own Krylov space, given only ``v -> A v`` (Saad & Schultz 1986; restarted, from ``x = 0``).

Written here rather than taken from scipy (``scipy.sparse.linalg.gmres``): the matrix-free
Newton solves of the implicit methods need the products in torch (``func``'s Jacobian-vector
products, on any device, under autograd in the backward pass) and one solve per batch row,
all rows at once. Modified Gram-Schmidt; the small least-squares problem is solved afresh each
iteration (``torch.linalg.lstsq``), which at the Krylov dimensions used here (tens) costs less
than the products.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

DEFAULT_KRYLOV_DIMENSION = 30
DEFAULT_RESTARTS = 3


@dataclass
class GmresResult:
    x: torch.Tensor  # (B, D)
    converged: torch.Tensor  # (B,) bool: residual <= rtol |b|
    products: int  # calls of matvec (each on the whole batch)


def gmres(matvec, rhs: torch.Tensor, rtol: float, dimension: int = DEFAULT_KRYLOV_DIMENSION,
          restarts: int = DEFAULT_RESTARTS) -> GmresResult:
    rows, dim = rhs.shape
    dimension = min(dimension, dim)
    target = rtol * torch.linalg.vector_norm(rhs, dim=1)
    x = torch.zeros_like(rhs)
    residual, products = rhs, 0
    converged = torch.zeros(rows, dtype=torch.bool, device=rhs.device)
    for cycle in range(restarts):
        if cycle > 0:
            residual = rhs - matvec(x)
            products += 1
        beta = torch.linalg.vector_norm(residual, dim=1)
        converged = beta <= target
        if bool(converged.all()):
            break
        basis = [residual / torch.where(beta == 0, torch.ones_like(beta), beta)[:, None]]
        hessenberg = torch.zeros(rows, dimension + 1, dimension, dtype=rhs.dtype, device=rhs.device)
        first = torch.zeros(rows, dimension + 1, 1, dtype=rhs.dtype, device=rhs.device)
        first[:, 0, 0] = beta
        # Rows whose Krylov space has stopped growing (a zero residual, or a zero new direction): their later
        # columns would be zero, and the small system rank-deficient. CUDA's lstsq has only the "gels" driver,
        # which assumes full rank and returns nan there; a unit diagonal keeps the rank and gives those
        # columns the coefficient 0, the solution the CPU's rank-revealing driver returns.
        stopped = beta == 0
        for j in range(dimension):
            w = matvec(basis[j])
            products += 1
            for i in range(j + 1):
                coefficient = (w * basis[i]).sum(dim=1)
                hessenberg[:, i, j] = coefficient
                w = w - coefficient[:, None] * basis[i]
            norm = torch.linalg.vector_norm(w, dim=1)
            hessenberg[:, j + 1, j] = norm
            hessenberg[:, j, j] = torch.where(stopped, torch.ones_like(norm), hessenberg[:, j, j])
            stopped = stopped | (norm == 0)
            basis.append(w / torch.where(norm == 0, torch.ones_like(norm), norm)[:, None])
            small = hessenberg[:, : j + 2, : j + 1]
            coefficients = torch.linalg.lstsq(small, first[:, : j + 2]).solution
            left = torch.linalg.vector_norm(first[:, : j + 2] - small @ coefficients, dim=(1, 2))
            # A row whose space stopped growing (norm 0) holds its exact solution.
            if bool(((left <= target) | (norm == 0)).all()) or j == dimension - 1:
                x = x + (torch.stack(basis[: j + 1], dim=2) @ coefficients).squeeze(-1)
                break
    else:
        residual = rhs - matvec(x)
        products += 1
        converged = torch.linalg.vector_norm(residual, dim=1) <= target
    return GmresResult(x=x, converged=converged, products=products)
