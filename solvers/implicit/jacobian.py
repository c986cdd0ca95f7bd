"""Jacobians ``df/dy`` of a batch of independent rows: from the user, from ``torch.func``, or
from plain autograd.

Rows of a ``(B, D)`` state are independent problems, so each row's Jacobian is
``D x D``, and the Jacobian of the batch-summed output ``sum_b f_b`` with respect to
``y`` holds all ``B`` of them: its ``i``-th vector-Jacobian product with ``e_i`` is
row ``i`` of every row's Jacobian. Two ways to get them:

- ``torch.func``: one ``vjp`` of ``f``, its pullback ``vmap``-ed over the ``D`` basis
  vectors: one batched backward pass. It needs a ``func`` that ``torch.func`` can
  transform: built of torch ops whose backward ``vmap`` can batch (a custom
  ``autograd.Function`` needs ``setup_context`` and a vmap rule), not run under
  saved-tensor hooks (``torch.utils.checkpoint`` replays).
- reverse passes: ``D`` calls of ``torch.autograd.grad``, one per output component.
  It needs nothing of ``func`` but autograd, and is the fallback.

``JacobianSource`` tries ``torch.func`` on its first call and falls back for the rest of
the solve if that raises; ``path`` says which one served (solve statistics report it).
States of at most ``SMALL_STATE`` components per row take the reverse passes from the
start: there, ``D`` passes cost less than ``torch.func``'s fixed cost (one row: 136 us
against 242 us at D = 2, about even at D = 3 and 4, and ``torch.func`` 2x faster at D = 8).

With ``options["jvp"]`` there is no matrix at all (``matrix_free``): the ESDIRK methods
solve their Newton systems by GMRES on the user's Jacobian-vector products, and the
gradients' transposed systems on autograd's vector-Jacobian products.
"""

from __future__ import annotations

import torch
from torch.func import vjp, vmap

TORCH_FUNC, REVERSE_PASSES, USER, JVP = "torch.func", "reverse passes", "user jac", "jvp"
SMALL_STATE = 3


def row_jacobians(field, t: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(J, f)`` with ``J[b, i, j] = d f_i / d y_j`` of row ``b``, both detached: ``D`` reverse passes.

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


def func_row_jacobians(field, t: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """The same ``J`` as ``row_jacobians``, through ``torch.func``: raises where ``vmap`` cannot trace ``field``."""
    rows, dim = y.shape
    with torch.enable_grad():
        _, pullback = vjp(lambda state: field(t, state), y.detach())
        basis = torch.eye(dim, dtype=y.dtype, device=y.device)[:, None, :].expand(dim, rows, dim)
        (grads,) = vmap(pullback)(basis)  # (output component, row, input component)
    return grads.permute(1, 0, 2).detach()


def _keep(tensor):
    return tensor


class JacobianSource:
    """Row Jacobians from ``options["jac"]`` when given, else ``torch.func``, else reverse passes.

    A user ``jac(t, y)`` takes the same arguments as ``func`` and returns
    ``(D, D)`` for an unbatched state or ``(B, D, D)`` for a batch, ``D`` being the
    size of one (flattened) row.
    """

    def __init__(self, field, user_jac=None, user_jvp=None):
        self.field = field
        self.user_jac, self.user_jvp = user_jac, user_jvp
        self.evaluations = 0  # Jacobians made, or with user_jvp its products
        self.path = USER if user_jac is not None else JVP if user_jvp is not None else None
        self.fallback_reason: str | None = None

    @property
    def matrix_free(self) -> bool:
        return self.user_jvp is not None

    def product(self, t: torch.Tensor, y: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """``J(t, y) v`` for each row, from ``options["jvp"]`` (called as ``jvp(t, y, v)`` in func's shapes)."""
        self.evaluations += 1
        t_user, y_user = self.field.user_arguments(t, y)
        with torch.no_grad():
            product = self.user_jvp(t_user, y_user, v.reshape(y_user.shape))
        if not isinstance(product, torch.Tensor) or product.shape != y_user.shape:
            shape = tuple(product.shape) if isinstance(product, torch.Tensor) else type(product).__name__
            raise ValueError(f"{self.field.method}: options['jvp'](t, y, v) returned {shape}, expected a tensor "
                             f"shaped like y, {tuple(y_user.shape)}")
        return product.to(v.dtype).reshape(v.shape)

    def transposed_product(self, t: torch.Tensor, y: torch.Tensor):
        """``u -> J(t, y)^T u`` for each row, by autograd through one evaluation of func (kept for reuse)."""
        with torch.enable_grad(), torch.autograd.graph.saved_tensors_hooks(_keep, _keep):
            state = y.detach().requires_grad_(True)
            f = self.field(t, state)

        def apply(u: torch.Tensor) -> torch.Tensor:
            if not f.requires_grad:
                return torch.zeros_like(u)
            with torch.enable_grad():
                (grad,) = torch.autograd.grad(f, state, u, retain_graph=True, allow_unused=True)
            return torch.zeros_like(u) if grad is None else grad
        return apply

    def __call__(self, t: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        if torch.is_inference_mode_enabled():
            # Inference tensors cannot enter a graph, and without one every Jacobian would come out zero
            # (Newton's iteration degraded to a fixed-point one): made outside inference mode, on copies.
            with torch.inference_mode(False):
                return self._matrix(t.clone(), y.clone())
        return self._matrix(t, y)

    def _matrix(self, t: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        self.evaluations += 1
        if self.path == USER:
            return self._from_user(t, y)
        if self.path is None and y.shape[-1] <= SMALL_STATE:
            self.path = REVERSE_PASSES
        if self.path in (None, TORCH_FUNC):
            try:
                jac = func_row_jacobians(self.field, t, y)
            except Exception as error:  # noqa: BLE001 (whatever vmap refuses, the reverse passes can do)
                # A real error in func raises again from the reverse passes. One that worked before can
                # still fail here: torch.func refuses to run under saved-tensor hooks (a checkpointed replay).
                self.fallback_reason = f"{type(error).__name__}: {str(error).splitlines()[0][:200]}"
                self.path = REVERSE_PASSES
            else:
                self.path = TORCH_FUNC
                return jac
        return row_jacobians(self.field, t, y)[0]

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
