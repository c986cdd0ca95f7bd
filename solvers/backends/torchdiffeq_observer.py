"""The observer the torchdiffeq backend puts around ``func``: the only thing it adds to a solve.

torchdiffeq reports neither how many evaluations a solve took nor how far it got before
failing, so the backend hands it an observer of ``func`` instead of ``func`` itself: it
counts evaluations, remembers the last time reached (for error messages), checks the first
output, and receives torchdiffeq's step callbacks for the accepted/rejected counts. For
scipy_solver it also enforces the evaluation budget, raising the exceptions below, which
the backend turns into SolverErrors.
"""

from __future__ import annotations

import math

from ..validation import all_finite, check_derivative


class _BudgetExhausted(Exception):
    """Raised inside the solve when scipy_solver has used up its evaluations of func."""


# scipy_solver: solve_ivp shrinks its step when func returns nan/inf (LSODA even carries on
# with a non-finite state), so a field that keeps doing so makes it crawl until the
# evaluation budget; this many non-finite evaluations end the solve instead.
MAX_NON_FINITE_EVALUATIONS = 1000


class _NonFiniteAgain(Exception):
    """Raised inside the solve when scipy_solver's func has returned nan/inf too often."""


class _ObservedFunc:
    """Wraps ``func`` for torchdiffeq: counts calls, tracks time, checks the first output.

    A plain class, not an nn.Module, to keep the per-evaluation cost to one
    Python call; parameters reach the adjoint through ``adjoint_params``.
    """

    def __init__(self, func, method: str, direction: float, start: float, max_nfe=None, attach=False):
        self.func = func
        self.method = method
        self.attach = attach
        self.direction = direction
        self.start = start
        self.max_nfe = max_nfe
        self.accepted_t = None
        self.non_finite = 0
        self.nfe = 0
        self.steps = 0
        self.rejected = 0
        self.last_t = None
        self._checked = False

    def __call__(self, t, y):
        self.nfe += 1
        if self.max_nfe is not None and self.nfe > self.max_nfe:
            raise _BudgetExhausted()
        self.last_t = t
        dy = self.func(t, y)
        if not self._checked:
            check_derivative(dy, y, self.method)
            self._checked = True
        if self.max_nfe is not None and not all_finite(dy):
            self.non_finite += 1
            if self.non_finite > MAX_NON_FINITE_EVALUATIONS:
                raise _NonFiniteAgain()
        if self.attach and not dy.requires_grad and y.requires_grad:
            # odeint_adjoint differentiates dy by y: a field that depends on neither y nor
            # a parameter (a function of t, a constant) would have no graph to go through.
            dy = dy + 0 * y
        return dy

    def time_reached(self):
        """The end of the last accepted step where known, else the last (finite) time evaluated.

        A nan step size makes torchdiffeq evaluate at t=nan before it gives up: that is no time reached.
        """
        if self.accepted_t is not None:
            return self.accepted_t
        last = None if self.last_t is None else float(self.last_t.detach())
        return last if last is not None and math.isfinite(last) else self.start

    def begin_backward(self):
        """odeint_adjoint's backward solve begins (with_translated_backward says so)."""

    def backward_time_reached(self):
        """How far the backward solve got: unknown, except for the adaptive methods."""
        return None


class _ObservedFixedGrid(_ObservedFunc):
    def callback_step(self, t0, y0, dt):
        self.steps += 1


class _ObservedAdaptive(_ObservedFunc):
    def time_reached(self):
        """The end of the last accepted step; the start while none was accepted."""
        return self.start if self.accepted_t is None else self.accepted_t

    def callback_accept_step(self, t0, y0, dt):
        # torchdiffeq hands over the real t0 but dt of its (possibly negated) time axis.
        self.steps += 1
        self.accepted_t = float(t0.detach()) + self.direction * float(dt.detach())

    def callback_reject_step(self, t0, y0, dt):
        self.rejected += 1

    def begin_backward(self):
        self.backward_t = None

    def backward_time_reached(self):
        """The end of the backward solve's last accepted step; before one, its start (the forward's end)."""
        return self.accepted_t if self.backward_t is None else self.backward_t

    def callback_accept_step_adjoint(self, t0, y0, dt):
        # The backward solve runs against the forward direction, on its own (negated) time axis.
        self.backward_t = float(t0.detach()) - self.direction * float(dt.detach())
