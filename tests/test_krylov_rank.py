"""GMRES on CUDA's least-squares driver (issue 25, found while readying the GPU path).

``torch.linalg.lstsq`` on CUDA has only the "gels" driver, which assumes a full-rank matrix. A row
whose Krylov space stops growing early (a zero right-hand side, or an operator that the first
directions already span) leaves zero columns in GMRES's small system. The CPU default driver copes;
CUDA's "gels" divides by the zero diagonal of R. These tests solve as "gels" does on CUDA: a QR
without pivoting and a triangular solve, with no rank check (LAPACK's own gels on the CPU checks).
"""

import pytest
import torch

from node_rl.solvers.implicit import krylov


class _Solution:
    def __init__(self, solution):
        self.solution = solution


def _gels_as_on_cuda(a, b, **_):
    q, r = torch.linalg.qr(a)
    return _Solution(torch.linalg.solve_triangular(r, q.mT @ b, upper=True))


@pytest.fixture
def gels_only(monkeypatch):
    monkeypatch.setattr(krylov.torch.linalg, "lstsq", _gels_as_on_cuda)


def test_a_zero_row_beside_others_solves_exactly_under_gels(gels_only):
    torch.manual_seed(0)
    matrix = torch.eye(6, dtype=torch.float64) * 2 + 0.1 * torch.randn(6, 6, dtype=torch.float64)
    rhs = torch.randn(3, 6, dtype=torch.float64)
    rhs[1] = 0.0  # its residual is zero from the start: every column of its small system is zero
    symmetric = matrix.T @ matrix
    result = krylov.gmres(lambda v: v @ symmetric.T, rhs, rtol=1e-10)
    assert torch.isfinite(result.x).all(), result.x
    assert bool(result.converged.all())
    torch.testing.assert_close(result.x, torch.linalg.solve(symmetric, rhs.T).T, rtol=1e-8, atol=1e-10)
    assert bool((result.x[1] == 0).all())
