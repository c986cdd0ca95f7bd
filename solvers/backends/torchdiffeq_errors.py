"""torchdiffeq's failures as SolverErrors, in the forward solve and in odeint_adjoint's backward one.

torchdiffeq reports a solve it cannot finish with a bare AssertionError ("max_num_steps
exceeded", "underflow in dt", "non-finite values in state"). ``raise_translated`` turns
it into the SolverError the design promises, naming the cause and the time reached, by
one table (``TRANSLATIONS``) of those messages, pinned to torchdiffeq 0.2.5.

odeint_adjoint runs a second solve, of the adjoint ODE, inside ``loss.backward()``, where
no ``try`` around the forward call can see it fail. ``with_translated_backward`` puts
torchdiffeq's solve under an autograd Function of ours whose backward runs torchdiffeq's
inside a ``try``, so the backward solve's failures are translated the same way.
``node_rl.odeint_adjoint`` does not come through here: it keeps torchdiffeq's own errors.
"""

from __future__ import annotations

import math
import os
from typing import Callable, NoReturn, Optional, Protocol

import torch

from ..errors import SolverError

# What a budget message suggests when an explicit method runs out.
STIFF_HINT = "if the problem is stiff, an implicit method (radau5, scipy:BDF) needs far fewer steps"


def _underflow(message: str, backward: bool) -> tuple[str, dict]:
    return f"step size underflow{_where(backward)} ({message})", {"finite": _finite_step(message)}


def _step_budget(message: str, backward: bool) -> tuple[str, dict]:
    # odeint_adjoint's backward solve takes the forward's options, its budget included.
    shared = " (the backward solve has the same budget)" if backward else ""
    return (f"step budget exhausted{_where(backward)} ({message}: torchdiffeq counts attempted steps per output "
            f"interval); raise options['max_num_steps']{shared}, or {STIFF_HINT}", {"budget": True})


def _non_finite_state(message: str, backward: bool) -> tuple[str, dict]:
    state = "the adjoint state" if backward else "the state"
    return f"{state} became non-finite (nan or inf){_where(backward)}", {}


def _where(backward: bool) -> str:
    return " in the backward (adjoint) solve" if backward else ""


# torchdiffeq 0.2.5's assertions that mean a solve could not finish (all three in rk_common.py,
# RKAdaptiveStepsizeODESolver), as (a text in the message, its translation): the first found wins.
# A torchdiffeq that rewords one would turn it into "rejected the request": each row is triggered for
# real in tests/test_torchdiffeq_errors.py (forward) and tests/test_backsolve_errors.py (backward).
TRANSLATIONS: tuple[tuple[str, Callable[[str, bool], tuple[str, dict]]], ...] = (
    ("underflow", _underflow),  # 'underflow in dt {dt}'
    ("max_num_steps", _step_budget),  # 'max_num_steps exceeded ({n_steps}>={max_num_steps})'
    ("non-finite", _non_finite_state),  # 'non-finite values in state `y`: {y0}'
)


def raise_translated(error: AssertionError, method: str, t_reached: Optional[float], *,
                     backward: bool = False) -> NoReturn:
    """Raises the SolverError (or ValueError) for one of torchdiffeq's AssertionErrors.

    An assertion that is not torchdiffeq's (the user's own, inside func) is raised unchanged;
    one of torchdiffeq's that is not in TRANSLATIONS (its checks of the arguments) is a ValueError.
    ``backward``: the assertion came from odeint_adjoint's backward (adjoint) solve.
    """
    if not raised_inside(error, ("torchdiffeq",)):
        raise error
    message = str(error)
    for pattern, translate in TRANSLATIONS:
        if pattern in message:
            cause, flags = translate(message, backward)
            raise SolverError(method, t_reached, cause, **flags) from error
    raise ValueError(f"{method}: torchdiffeq rejected the request: {message}") from error


def _finite_step(message: str) -> bool:
    """Whether torchdiffeq's 'underflow in dt X' is about a positive step X.

    A nan derivative makes the step size nan, which torchdiffeq replaces by min_step
    (0 by default) before it asserts: that underflow is not a finite one.
    """
    try:
        dt = float(message.rsplit(" ", 1)[-1])
    except ValueError:
        return False
    return math.isfinite(dt) and dt > 0


def raised_inside(error: BaseException, packages: tuple) -> bool:
    """Whether the innermost frame of ``error``'s traceback is in one of these installed packages."""
    frame = error.__traceback__
    while frame.tb_next is not None:
        frame = frame.tb_next
    return any(f"{os.sep}{package}{os.sep}" in frame.tb_frame.f_code.co_filename for package in packages)


class BackwardTracker(Protocol):
    """Follows the backward solve for its error message (the backend's observer of func)."""

    def begin_backward(self) -> None: ...

    def backward_time_reached(self) -> Optional[float]: ...  # None: unknown


def with_translated_backward(solve: Callable, y0: torch.Tensor, t: torch.Tensor, params: tuple, method: str,
                             tracker: BackwardTracker) -> torch.Tensor:
    """``solve(y0, t)`` (an odeint_adjoint call), its backward solve's failures raised as SolverErrors.

    Where no gradient can be wanted, ``solve`` runs as it is: nothing is added to that path.
    """
    if not torch.is_grad_enabled() or not any(x.requires_grad for x in (y0, t, *params)):
        return solve(y0, t)
    return _TranslatedBackward.apply(solve, method, tracker, y0, t, *params)


class _TranslatedBackward(torch.autograd.Function):
    """An odeint_adjoint solve whose graph (torchdiffeq's own, one node) is ours to backpropagate."""

    @staticmethod
    def forward(ctx, solve, method, tracker, y0, t, *params):
        # Fresh leaves for y0 and t, so that the inner graph ends at tensors we can ask
        # torch.autograd.grad about; params reach torchdiffeq as themselves (its adjoint_params).
        inner_y0 = y0.detach().requires_grad_(y0.requires_grad)
        inner_t = t.detach().requires_grad_(t.requires_grad)
        with torch.enable_grad():
            ys = solve(inner_y0, inner_t)
        # Not save_for_backward: ys must keep its graph. It shares storage with the output.
        ctx.inner = (ys, (inner_y0, inner_t, *params))
        ctx.method, ctx.tracker = method, tracker
        return ys.detach()

    @staticmethod
    def backward(ctx, grad_ys):
        ys, inputs = ctx.inner
        wanted = [i for i, x in enumerate(inputs) if x.requires_grad]
        ctx.tracker.begin_backward()
        try:
            # retain_graph: a caller's backward(retain_graph=True) may come back through here.
            grads = torch.autograd.grad(ys, [inputs[i] for i in wanted], grad_ys, allow_unused=True,
                                        retain_graph=True)
        except AssertionError as error:
            raise_translated(error, ctx.method, ctx.tracker.backward_time_reached(), backward=True)
        out = [None] * len(inputs)
        for i, grad in zip(wanted, grads):
            out[i] = grad
        return (None, None, None, *out)
