"""Gradients through implicit steps by the implicit function theorem, not through Newton.

The forward solve runs without a graph and records each accepted step: its time,
size, start state and converged stage increments ``Z*``. Gradients then come from
one differentiable step per record:

    Z = Z* - S(G(Z*)),    S(g) = 0 in value, with derivative M^-1,

where ``G`` is the stage residual evaluated with autograd and ``M = dG/dZ`` at
``Z*`` (exact: Jacobians at every stage point). So ``Z`` has the value ``Z*`` and
the derivative ``dZ = -M^-1 dG``: the implicit-function-theorem derivative. The
forward pass costs one residual evaluation per step; ``M`` is built, factored and
solved transposed only in the backward pass (``_ImplicitSolve``), whatever the
number of Newton iterations. Because ``G`` goes through autograd, tensors captured
by ``func`` get their gradients without being listed.

``replay`` uses this for ``adjoint=None`` (and so for ``"checkpoint"``), keeping
one graph per step; ``backsolve`` walks the records backwards, recomputing one
step's graph at a time from the stored state (the discrete adjoint): integrating
a stiff state backwards in time is unstable, so the states are kept instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .krylov import gmres
from .newton import StageGrid, iteration_matrix, residual

# The gradients' transposed systems, matrix-free: solved well below the solve's own tolerances.
GRADIENT_KRYLOV_RTOL = 1e-10


@dataclass(frozen=True)
class Coefficients:
    """A tableau's ``a``, ``c`` and output weights ``d`` as tensors; ``lower`` when ``a`` is lower
    triangular (a diagonally implicit method), whose exact Newton matrix is solved stage by stage."""

    a: torch.Tensor
    c: torch.Tensor
    d: torch.Tensor
    lower: bool = False

    @classmethod
    def of(cls, tableau, like: torch.Tensor) -> "Coefficients":
        def tensor(values):
            return torch.tensor(values, dtype=like.dtype, device=like.device)

        a = tensor(tableau.a)
        return cls(a=a, c=tensor(tableau.c), d=tensor(tableau.output_weights), lower=bool((a.triu(1) == 0).all()))


@dataclass
class StepRecord:
    """One accepted step of every row (``h == 0`` where a row did not step)."""

    t: torch.Tensor  # (B,) start times
    h: torch.Tensor  # (B,)
    y: torch.Tensor  # (B, D) start state
    z: torch.Tensor  # (B, s, D) converged stage increments
    output: torch.Tensor  # (B,) index of the output time reached by this step, -1 if none


class _StepSpec:
    """What ``_ImplicitSolve`` needs to rebuild a step's exact Newton matrix in the backward pass."""

    def __init__(self, jacobian, coefficients, t, y, h, z):
        self.jacobian, self.coefficients = jacobian, coefficients
        self.t, self.y, self.h, self.z = t, y, h, z


class _ImplicitSolve(torch.autograd.Function):
    """Zero in value; its vector-Jacobian product is ``M^-T v`` with ``M`` the exact ``dG/dZ``."""

    @staticmethod
    def forward(ctx, g, spec: _StepSpec):
        ctx.spec = spec
        return torch.zeros_like(g)

    @staticmethod
    def backward(ctx, grad):
        spec = ctx.spec
        a, c = spec.coefficients.a, spec.coefficients.c
        rows, stages, dim = spec.z.shape
        times, states = [spec.t + float(c[j]) * spec.h for j in range(stages)], spec.y.unsqueeze(1) + spec.z
        if spec.jacobian.matrix_free:  # options["jvp"] (a lower-triangular method): J^T u by autograd
            products = [spec.jacobian.transposed_product(times[j], states[:, j]) for j in range(stages)]
            with torch.no_grad():
                return _solve_lower_transposed(a, products, spec.h, grad), None
        with torch.no_grad():
            exact = [spec.jacobian(times[j], states[:, j]) for j in range(stages)]
            if spec.coefficients.lower:
                jacobians = [_transposed_product_of(matrix) for matrix in exact]
                return _solve_lower_transposed(a, jacobians, spec.h, grad, exact), None
            lu = torch.linalg.lu_factor(iteration_matrix(a, exact, spec.h))
            solved = torch.linalg.lu_solve(*lu, grad.reshape(rows, stages * dim, 1), adjoint=True)
        return solved.reshape(rows, stages, dim), None


def _transposed_product_of(jacobian):
    return lambda u: torch.einsum("bij,bi->bj", jacobian, u)


def _solve_lower_transposed(a, transposed_products, h, grad, jacobians=None):
    """``M^-T g`` for ``M = I - h [a_ij J_j]`` with ``a`` lower triangular, by block back substitution:

        (I - h a_jj J_j)^T x_j = g_j + h J_j^T sum_{i>j} a_ij x_i,    j = s-1, ..., 0,

    ``s`` systems of ``D x D`` instead of one of ``sD x sD`` (7 stages: about 50x less work).
    ``transposed_products[j]`` is ``u -> J_j^T u``; each system is solved with ``jacobians[j]``
    where given, else by GMRES on those products.
    """
    stages = a.shape[0]
    h = h.to(grad.dtype).view(-1, 1)
    identity = torch.eye(grad.shape[-1], dtype=grad.dtype, device=grad.device)
    solved = [None] * stages
    for j in reversed(range(stages)):
        later = [float(a[i, j]) * solved[i] for i in range(j + 1, stages) if float(a[i, j]) != 0]
        rhs = grad[:, j]
        if later:
            rhs = rhs + h * transposed_products[j](sum(later))
        diagonal = float(a[j, j])
        if diagonal == 0:
            solved[j] = rhs
        elif jacobians is None:
            product = transposed_products[j]
            solved[j] = gmres(lambda u, product=product, diagonal=diagonal: u - h * diagonal * product(u), rhs,
                              rtol=GRADIENT_KRYLOV_RTOL).x
        else:
            matrix = identity - (h * diagonal)[..., None] * jacobians[j]
            solved[j] = torch.linalg.solve(matrix.transpose(1, 2), rhs.unsqueeze(-1)).squeeze(-1)
    return torch.stack(solved, dim=1)


def differentiable_step(field, jacobian, coefficients: Coefficients, t, y, h, z_solved) -> torch.Tensor:
    """``y_next`` (the value of the recorded step) with the implicit-function-theorem derivative."""
    z_solved = z_solved.detach()
    g = residual(field, coefficients.a, StageGrid(coefficients.c, t, h, y.dtype), y, z_solved)
    z = z_solved - _ImplicitSolve.apply(g, _StepSpec(jacobian, coefficients, t, y.detach(), h, z_solved))
    return y + torch.einsum("j,bjd->bd", coefficients.d, z)


def replay(field, jacobian, coefficients, y0_rows, records: list[StepRecord], n_outputs: int) -> torch.Tensor:
    """The outputs ``(T, B, D)`` rebuilt from the records with a graph to ``y0`` and ``func``'s tensors."""
    outputs = [y0_rows] + [torch.zeros_like(y0_rows)] * (n_outputs - 1)
    y = y0_rows
    for record in records:
        y = differentiable_step(field, jacobian, coefficients, record.t, y, record.h, record.z)
        outputs = _capture(outputs, record.output, y)
    return torch.stack(outputs)


def _capture(outputs, reached, y):
    for index in reached[reached >= 0].unique().tolist():
        outputs[index] = torch.where((reached == index)[:, None], y, outputs[index])
    return outputs


class _DiscreteAdjoint(torch.autograd.Function):
    @staticmethod
    def forward(ctx, run, field, jacobian, coefficients, stats_out: list, y0_rows, *params):
        ys, records, stats = run()
        stats_out.append(stats)
        ctx.field, ctx.jacobian, ctx.coefficients, ctx.records = field, jacobian, coefficients, records
        ctx.save_for_backward(*params)
        return ys

    @staticmethod
    def backward(ctx, grad_ys):
        params = ctx.saved_tensors
        adjoint = torch.zeros_like(grad_ys[0])
        grad_params = [torch.zeros_like(p) for p in params]
        for record in reversed(ctx.records):
            reached = record.output
            for index in reached[reached >= 0].unique().tolist():
                adjoint = adjoint + torch.where((reached == index)[:, None], grad_ys[index], 0.0)
            with torch.enable_grad():
                y = record.y.detach().requires_grad_(True)
                y_next = differentiable_step(ctx.field, ctx.jacobian, ctx.coefficients, record.t, y, record.h, record.z)
                grads = torch.autograd.grad(y_next, (y, *params), adjoint, allow_unused=True)
            adjoint = grads[0]
            for k, grad in enumerate(grads[1:]):
                if grad is not None:
                    grad_params[k] = grad_params[k] + grad
        return (None, None, None, None, None, adjoint + grad_ys[0], *grad_params)


def discrete_adjoint(run, field, jacobian, coefficients, y0_rows, params):
    """``run() -> (ys, records, stats)`` solved without a graph; gradients by the discrete adjoint."""
    stats_out: list = []
    ys = _DiscreteAdjoint.apply(run, field, jacobian, coefficients, stats_out, y0_rows, *params)
    return ys, stats_out[0]
