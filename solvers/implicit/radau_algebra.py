"""The algebra of radau5 that both of its paths use (``radau.py`` on torch, ``host/radau.py`` on NumPy):
the eigen-decomposition of ``A^-1`` that splits the Newton system, and the Lagrange basis that
extrapolates the last step's collocation polynomial."""

from __future__ import annotations

import numpy as np
import torch

from .tableaux import RADAU_IIA_5


def _eigen_transform(a) -> tuple[np.ndarray, float, complex]:
    """``(T, gamma, alpha - i beta)`` with ``T^-1 A^-1 T = [[gamma, 0, 0], [0, alpha, beta], [0, -beta, alpha]]``.

    Computed from the tableau rather than typed in: the columns of ``T`` are the real
    eigenvector of ``A^-1`` and the real and imaginary parts of the eigenvector of
    ``alpha + i beta`` (any scaling of them works).
    """
    eigenvalues, vectors = np.linalg.eig(np.linalg.inv(np.array(a, dtype=np.float64)))
    real = int(np.argmin(np.abs(eigenvalues.imag)))
    upper = int(np.argmax(eigenvalues.imag))
    transform = np.stack([vectors[:, real].real, vectors[:, upper].real, vectors[:, upper].imag], axis=1)
    return transform, float(eigenvalues[real].real), complex(eigenvalues[upper].conjugate())


TRANSFORM, GAMMA, ALPHA_MINUS_I_BETA = _eigen_transform(RADAU_IIA_5.a)


def lagrange_coefficients(c: torch.Tensor) -> torch.Tensor:
    """``C[p, k]``: the Lagrange basis of nodes (0, c1, c2, c3) for the nodes c1..c3, as
    coefficients of 1, x, x^2, x^3, so that ``L_k(x) = sum_p x^p C[p, k]``."""
    nodes = torch.cat([torch.zeros(1, dtype=torch.float64), c.detach().cpu().double()])
    vandermonde = torch.stack([nodes ** p for p in range(4)], dim=1)  # (node, power)
    return torch.linalg.inv(vandermonde)[:, 1:].to(c.device)
