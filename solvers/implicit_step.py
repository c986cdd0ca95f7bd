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

from .implicit_tableaux import ImplicitTableau
from .newton import StageGrid, iteration_matrix, residual


@dataclass(frozen=True)
class Coefficients:
    """A tableau's ``a``, ``c`` and output weights ``d`` as tensors."""

    a: torch.Tensor
    c: torch.Tensor
    d: torch.Tensor

    @classmethod
    def of(cls, tableau: ImplicitTableau, like: torch.Tensor) -> "Coefficients":
        def tensor(values):
            return torch.tensor(values, dtype=like.dtype, device=like.device)

        return cls(a=tensor(tableau.a), c=tensor(tableau.c), d=tensor(tableau.output_weights))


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
        with torch.no_grad():
            exact = [spec.jacobian(spec.t + float(c[j]) * spec.h, spec.y + spec.z[:, j]) for j in range(stages)]
            lu = torch.linalg.lu_factor(iteration_matrix(a, exact, spec.h))
            solved = torch.linalg.lu_solve(*lu, grad.reshape(rows, stages * dim, 1), adjoint=True)
        return solved.reshape(rows, stages, dim), None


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
