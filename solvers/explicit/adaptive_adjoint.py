"""The adjoint of the in-house adaptive pairs: torchdiffeq's ``odeint_adjoint``, run by ``AdaptiveRK``.

The forward solve keeps no graph. The backward pass integrates, from each output time to the one
before, the augmented state ``z = [y, a, g]`` (one flat tensor)::

    dy/dt = f(t, y),   da/dt = -a^T df/dy,   dg/dt = -a^T df/dtheta

then re-anchors ``y`` to the stored forward state and adds the output's incoming gradient to ``a``,
as torchdiffeq 0.2.5 does. Its error norm is torchdiffeq's too: the largest of ``norm(y)``,
``norm(a)`` (the forward solve's norm) and the parameters' RMS norms, each reduced as torchdiffeq
reduces it (in float32 the last bit of the norm moves the steps); the seminorm leaves the
parameters out, so that their adjoint, which nothing downstream of a step reads, cannot shrink the
steps (Kidger et al., "Hey, that's not an ODE", 2021).

torchdiffeq's augmented state also holds the time's adjoint ``a_t`` (``da_t/dt = -a^T df/dt``), and
integrates it even when no gradient is wanted for ``t``: its augmented dynamics write
``t = t_.requires_grad_(True)``, which makes the very time they pass ``func`` require a gradient. So for
a field that depends on ``t`` its backward steps are also sized by ``a_t``'s error (more steps than
without it). ``node_rl.odeint_adjoint`` integrates ``a_t`` as torchdiffeq does
(``AdjointSolve.time_adjoint``), so that its backward steps are torchdiffeq's for every field;
``solve(..., adjoint="backsolve")`` leaves it out (nothing reads it). A gradient through ``t`` is
torchdiffeq's to serve.

Why written here: torchdiffeq's backward is its own forward solver on a tuple state (with its
wrappers and per-step tensor bookkeeping); this is the in-house stepper on one flat tensor, one
``torch.cat`` per evaluation to join the vector-Jacobian products.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import torch

from ..adjoint import AdjointDynamics
from ..errors import SolverError
from .adaptive_rk import AdaptiveRK
from .step_control import StepControl, _rms


@dataclass(frozen=True)
class AdjointSolve:
    """How one ``odeint_adjoint`` call solves forward and backward."""

    forward: AdaptiveRK
    forward_control: StepControl
    backward: AdaptiveRK
    backward_control: StepControl  # its norm is made per call (``adjoint_norm``), over the augmented state
    method: str
    assertion_errors: bool = False  # odeint_adjoint's: a failed backward solve is an AssertionError, as torchdiffeq's
    time_adjoint: bool = False  # odeint_adjoint's: z = [a_t, y, a, g], a_t integrated as torchdiffeq integrates it

    def __post_init__(self):
        norm = self.backward_control.norm
        if isinstance(norm, AdjointNorm) and norm.time_adjoint != self.time_adjoint:
            raise ValueError("the backward norm's layout of z must be the solve's (time_adjoint)")


class AdjointNorm:
    """The backward solve's error norm on our flat ``z = [a_t, y, a, g...]`` (``[y, a, g...]`` without the
    time's adjoint), computed by a norm in torchdiffeq's form, over the tuple ``(t, y, a, *g)`` (``t`` the
    time's adjoint, or a zero; ``y`` and ``a`` in the state's shape; each ``g`` in its parameter's shape).

    That norm sits in ``options["norm"]``, the dict torchdiffeq's backward node exposes as
    ``adjoint_options`` (the output's ``grad_fn.adjoint_options``): code that reads or replaces it there,
    as torchdiffeq's own tests do, sees and changes the norm the backward solve uses."""

    def __init__(self, tuple_norm: Callable, shape: torch.Size, params: tuple, time_adjoint: bool = False):
        self.options = {"norm": tuple_norm}
        self.shape, self.n = shape, shape.numel()
        self.param_shapes = [p.shape for p in params]
        self.time_adjoint = time_adjoint

    def __call__(self, z):
        if self.time_adjoint:
            time, z = z[0], z[1:]
        else:
            time = torch.zeros((), dtype=z.dtype, device=z.device)
        n = self.n
        parts = [time, z[:n].view(self.shape), z[n:2 * n].view(self.shape)]
        start = 2 * n
        for shape in self.param_shapes:
            parts.append(z[start:start + shape.numel()].view(shape))
            start += shape.numel()
        return self.options["norm"](tuple(parts))


def adjoint_norm(state_norm: Optional[Callable], shape: torch.Size, params: tuple, user_norm, *,
                 split_state=None, time_adjoint: bool = False) -> AdjointNorm:
    """torchdiffeq's norm of the augmented state: the largest of ``|t|``, ``norm(y)``, ``norm(a)`` (the
    forward solve's norm; None: RMS) and the parameters' RMS norms.

    ``user_norm`` is ``adjoint_options["norm"]``: None (that default), ``"seminorm"`` (the parameters
    left out) or a callable, given torchdiffeq's tuple ``(t, y, a, *g)`` (with ``y`` and ``a`` spread into
    their parts, for a tuple state: ``split_state`` splits them). ``time_adjoint``: ``z`` begins with ``a_t``."""

    measure = state_norm if state_norm is not None else _rms
    if callable(user_norm):
        if split_state is None:
            return AdjointNorm(user_norm, shape, params, time_adjoint)
        return AdjointNorm(lambda parts: user_norm((parts[0], *split_state(parts[1]), *split_state(parts[2]),
                                                    *parts[3:])), shape, params, time_adjoint)
    with_params = user_norm != "seminorm"

    def norm(parts):
        t, y, a, *g = parts
        values = [t.abs(), measure(y), measure(a)] + ([_rms(p) for p in g] if with_params else [])
        return torch.stack([torch.as_tensor(v, dtype=y.dtype, device=y.device).reshape(()) for v in values]).max()
    return AdjointNorm(norm, shape, params, time_adjoint)


class TimedAdjointDynamics:
    """torchdiffeq 0.2.5's augmented field on ``z = [a_t, y, a, g]``: ``AdjointDynamics``' with the time's adjoint
    in front, ``da_t/dt = -a^T df/dt``, differentiated as torchdiffeq does (the inputs ``(t, y, *params)``, in its
    order), so that the products round as its do. A field that does not depend on ``t`` gives ``a_t`` no change."""

    def __init__(self, func, state_shape: torch.Size, params: tuple):
        self.func, self.state_shape, self.params = func, state_shape, params
        self.numel = state_shape.numel()

    def __call__(self, t, z):
        n = self.numel
        y, a = z[1:n + 1].view(self.state_shape), z[n + 1:2 * n + 1].view(self.state_shape)
        with torch.enable_grad():
            t = t.detach().reshape(()).requires_grad_(True)
            y = y.detach().requires_grad_(True)
            dy = self.func(t, y)
            inputs = (t, y, *self.params)
            vjps = (torch.autograd.grad(dy, inputs, -a, allow_unused=True) if dy.requires_grad
                    else (None,) * len(inputs))
        vjp_t, *vjp_rest = [(torch.zeros_like(like) if vjp is None else vjp).reshape(-1).to(z.dtype)
                            for vjp, like in zip(vjps, inputs)]
        return torch.cat([vjp_t, dy.detach().reshape(-1), *vjp_rest])


class _Backsolve(torch.autograd.Function):
    @staticmethod
    def forward(ctx, solve: AdjointSolve, func, times: list, stats_out: list, y0, *params):
        with torch.no_grad():
            outputs, stats = solve.forward.solve(func, y0, times, solve.forward_control, method=solve.method)
        ys = torch.stack(outputs)
        stats_out.append(stats)
        ctx.solve, ctx.func, ctx.times = solve, func, times
        norm = solve.backward_control.norm
        if isinstance(norm, AdjointNorm):
            ctx.adjoint_options = norm.options  # torchdiffeq's place for the adjoint norm (see AdjointNorm)
        ctx.save_for_backward(ys, *params)
        return ys

    @staticmethod
    def backward(ctx, grad_ys):
        ys, *params = ctx.saved_tensors
        solve, times = ctx.solve, ctx.times
        shape = ys.shape[1:]
        n = shape.numel()
        if solve.time_adjoint:
            dynamics = TimedAdjointDynamics(ctx.func, shape, tuple(params))
        else:
            dynamics = AdjointDynamics(ctx.func, shape, tuple(params), per_sample=False)
        adj_y = grad_ys[-1].reshape(-1)
        adj_params = [torch.zeros(p.numel(), dtype=ys.dtype, device=ys.device) for p in params]
        try:
            adj_y, adj_params = _backward_pass(solve, dynamics, ys, grad_ys, times, adj_y, adj_params, n, params)
        except SolverError as error:
            failed = SolverError(error.method, error.t, f"in the backward (adjoint) solve: {error.cause}",
                                 budget=error.budget, finite=error.finite)
            if solve.assertion_errors:
                raise AssertionError(str(failed)) from failed
            raise failed from error
        grads = [g.view_as(p).to(p.dtype) for g, p in zip(adj_params, params)]
        return (None, None, None, None, adj_y.view(shape), *grads)


def _backward_pass(solve: AdjointSolve, dynamics, ys, grad_ys, times, adj_y, adj_params, n, params):
    """From the last output time to the first: ``(a, g)`` at ``t[0]``."""
    with torch.no_grad():
        # The time's adjoint, where it is integrated: carried from one interval to the next, as torchdiffeq does.
        adj_t = [torch.zeros(1, dtype=ys.dtype, device=ys.device)] if solve.time_adjoint else []
        start = len(adj_t)
        for i in range(len(times) - 1, 0, -1):
            z = torch.cat([*adj_t, ys[i].reshape(-1), adj_y, *adj_params])
            (z_end,), _ = solve.backward.solve(dynamics, z, [times[i], times[i - 1]], solve.backward_control,
                                               keep_outputs=False, method=solve.method)
            adj_t = [z_end[:start]] if start else []
            adj_y = z_end[start + n:start + 2 * n] + grad_ys[i - 1].reshape(-1)  # y itself restarts from ys[i - 1]
            offset = start + 2 * n
            for k, p in enumerate(params):
                adj_params[k] = z_end[offset:offset + p.numel()]
                offset += p.numel()
    return adj_y, adj_params


def backsolve(solve: AdjointSolve, func, y0: torch.Tensor, times: list, params: tuple):
    """``(ys, forward stats)``, with gradients for ``y0`` and ``params`` from the adjoint pass."""
    stats_out: list = []
    ys = _Backsolve.apply(solve, func, times, stats_out, y0, *params)
    return ys, stats_out[0]
