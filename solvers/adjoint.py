"""Gradient modes that work for any registered method.

``backsolve``: the forward solve keeps no graph; the backward pass integrates the
adjoint system ``[y, a, g]`` from the last time to the first with the same
method and controls (``da/dt = -a^T df/dy``, ``dg/dt = -a^T df/dtheta``),
re-anchoring ``y`` to the stored forward state at every output time. Memory is
that of one vector-field evaluation, whatever the number of steps.

``checkpoint``: each output interval (and, for fixed-grid methods, each run of
about sqrt(n) steps inside it) is solved under ``torch.utils.checkpoint``, so
only its starting state is stored and the interval is recomputed with a graph
during the backward pass.

Backends with an adjoint of their own (torchdiffeq) use it instead of the
generic backsolve; see ``Method.backsolve``.
"""

from __future__ import annotations

import torch
from torch.utils.checkpoint import checkpoint

from .fields_with_autograd import differentiates_inside
from .registry import Method, SolveConfig
from .stats import SolveStats
from .validation import check_adjoint_tolerance


class AdjointDynamics:
    """The augmented vector field ``z = [y, a, g]`` of the backward pass, as one flat tensor.

    The backward pass is one solve of the whole flattened system, so for a
    per-sample method the time is broadcast back to the ``(B, 1, ...)`` shape
    its ``func`` expects.
    """

    def __init__(self, func, state_shape, params, per_sample: bool):
        self.func = func
        self.state_shape = state_shape
        self.numel = state_shape.numel()
        self.params = params
        batched = per_sample and len(state_shape) >= 2
        self.time_shape = (state_shape[0],) + (1,) * (len(state_shape) - 1) if batched else ()

    def __call__(self, t, z):
        n = self.numel
        y = z[:n].view(self.state_shape)
        a = z[n:2 * n].view(self.state_shape)
        with torch.enable_grad():
            y = y.detach().requires_grad_(True)
            dy = self.func(t.reshape(()).expand(self.time_shape), y)
            inputs = (y, *self.params)
            # A field that ignores y and the parameters (a function of t only) has no graph.
            vjps = (torch.autograd.grad(dy, inputs, -a, allow_unused=True) if dy.requires_grad
                    else (None,) * len(inputs))
        pieces = [dy.detach().reshape(-1)]
        for vjp, like in zip(vjps, (y, *self.params)):
            pieces.append((torch.zeros_like(like) if vjp is None else vjp).reshape(-1).to(z.dtype))
        return torch.cat(pieces)


class _Backsolve(torch.autograd.Function):
    @staticmethod
    def forward(ctx, method: Method, func, t, config: SolveConfig, stats_out: list, y0, *params):
        ys, stats = method.integrate(func, y0, t, config)
        stats_out.append(stats)
        ctx.method, ctx.func, ctx.config = method, func, config
        ctx.save_for_backward(t, ys, *params)
        return ys

    @staticmethod
    def backward(ctx, grad_ys):
        t, ys, *params = ctx.saved_tensors
        state_shape = ys.shape[1:]
        n = state_shape.numel()
        dynamics = AdjointDynamics(ctx.func, state_shape, params, ctx.method.info.per_sample)
        adj_y = grad_ys[-1].reshape(-1)
        adj_params = [torch.zeros(p.numel(), dtype=ys.dtype, device=ys.device) for p in params]
        for i in range(len(t) - 1, 0, -1):
            z = torch.cat([ys[i].reshape(-1), adj_y, *adj_params])
            z_end = ctx.method.integrate(dynamics, z, t[i - 1:i + 1].flip(0), ctx.config)[0][-1]
            # The stored forward state replaces the backward-integrated one (less drift).
            adj_y = z_end[n:2 * n] + grad_ys[i - 1].reshape(-1)
            offset = 2 * n
            for k, p in enumerate(params):
                adj_params[k] = z_end[offset:offset + p.numel()]
                offset += p.numel()
        # A real parameter of a complex state: its gradient is the real part (the imaginary one is zero).
        grad_params = [(g.real if g.is_complex() and not p.is_complex() else g).view_as(p).to(p.dtype)
                       for g, p in zip(adj_params, params)]
        return (None, None, None, None, None, adj_y.view(state_shape), *grad_params)


def backsolve(method: Method, func, y0, t, config: SolveConfig, params: tuple):
    if method.backsolve is not None:
        try:
            return method.backsolve(func, y0, t, config, params)
        except RuntimeError as error:
            # A method's own adjoint that is another library's (torchdiffeq's) solves forward without
            # gradients, and cannot be made to give them to a field that needs them: said in one line.
            if not differentiates_inside(func, t[0], y0):
                raise
            raise ValueError(f"{config.method}: func differentiates inside its forward (torch.autograd.grad), and "
                             f"adjoint='backsolve' of {config.method} solves forward without gradients; use "
                             "adjoint=None or 'checkpoint', an in-house method (dopri5, bosh3, tsit5, rk4, radau5, "
                             "kvaerno5, ...), or enable gradients inside func") from error
    if method.info.adaptive:
        check_adjoint_tolerance(config)
    stats_out: list = []
    ys = _Backsolve.apply(method, func, t, config, stats_out, y0, *params)
    return ys, stats_out[0]


def checkpointed(method: Method, func, y0, t, config: SolveConfig):
    if not torch.is_grad_enabled():
        return method.integrate(func, y0, t, config)
    times = t.tolist()
    stats_seen: list = []

    def solve_piece(y, piece_t, piece_config):
        ys, stats = method.integrate(func, y, piece_t, piece_config)
        stats_seen.append(stats)
        return ys[-1]

    if method.split is not None:
        pieces_per_interval = method.split(times, config)
    else:
        pieces_per_interval = [[(ta, tb, config)] for ta, tb in zip(times, times[1:])]
    outputs = [y0]
    y = y0
    for pieces in pieces_per_interval:
        for ta, tb, piece_config in pieces:
            piece_t = torch.tensor([ta, tb], dtype=t.dtype, device=t.device)
            y = checkpoint(solve_piece, y, piece_t, piece_config, use_reentrant=False)
        outputs.append(y)
    # Recomputation in the backward pass appends more entries; only the forward ones count.
    forward_stats = stats_seen[:]
    return torch.stack(outputs), _sum_stats(forward_stats)


def _sum_stats(all_stats: list[SolveStats]) -> SolveStats:
    def total(key):
        values = [s[key] for s in all_stats]
        return None if any(v is None for v in values) else sum(values[1:], values[0])

    return SolveStats(nfe=total("nfe"), steps=total("steps"), rejected=total("rejected"))
