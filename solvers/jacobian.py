"""Jacobians ``df/dy`` of a batch of independent rows, from autograd or from the user.

Rows of a ``(B, D)`` state are independent problems, so each row's Jacobian is
``D x D``: ``D`` reverse-mode passes over the batch give all ``B`` of them. That
needs nothing of ``func`` but autograd (no vmap), and is cheap for the small
``D`` that dense Newton solves are for.
"""

from __future__ import annotations

import torch


def row_jacobians(field, t: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(J, f)`` with ``J[b, i, j] = d f_i / d y_j`` of row ``b``, both detached.

    The small graph built here is private: plain saved-tensor hooks shield it from an
    enclosing ``torch.utils.checkpoint``, whose hooks would otherwise recompute the whole
    checkpointed solve for every Jacobian.
    """
    with torch.enable_grad(), torch.autograd.graph.saved_tensors_hooks(_keep, _keep):
        y = y.detach().requires_grad_(True)
        f = field(t, y)
        if not f.requires_grad:  # f does not depend on y (or on anything differentiable)
            return torch.zeros(*y.shape, y.shape[-1], dtype=y.dtype, device=y.device), f.detach()
        dim = y.shape[-1]
        rows = []
        for i in range(dim):
            (grad,) = torch.autograd.grad(f[:, i].sum(), y, retain_graph=i < dim - 1, allow_unused=True)
            rows.append(torch.zeros_like(y) if grad is None else grad)
    return torch.stack(rows, dim=1), f.detach()


def _keep(tensor):
    return tensor


class JacobianSource:
    """Row Jacobians from ``options["jac"]`` when given, else from autograd.

    A user ``jac(t, y)`` takes the same arguments as ``func`` and returns
    ``(D, D)`` for an unbatched state or ``(B, D, D)`` for a batch, ``D`` being the
    size of one (flattened) row.
    """

    def __init__(self, field, user_jac=None):
        self.field = field
        self.user_jac = user_jac
        self.evaluations = 0

    def __call__(self, t: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        self.evaluations += 1
        if self.user_jac is None:
            return row_jacobians(self.field, t, y)[0]
        return self._from_user(t, y)

    def _from_user(self, t, y):
        field = self.field
        rows, dim = y.shape
        t_user, y_user = field.user_arguments(t, y)
        with torch.no_grad():
            jac = torch.as_tensor(self.user_jac(t_user, y_user), dtype=y.dtype, device=y.device)
        expected = (rows, dim, dim) if field.batched else (dim, dim)
        if tuple(jac.shape) != expected:
            raise ValueError(f"{field.method}: options['jac'] returned shape {tuple(jac.shape)}, expected {expected}")
        return jac.reshape(rows, dim, dim)
