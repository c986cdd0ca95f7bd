"""The one exception a solve raises when it cannot finish."""

from __future__ import annotations


class SolverError(RuntimeError):
    """A solve stopped before the last requested time.

    Raised for step-size underflow, an exhausted step budget, a state that became
    non-finite, a ``func`` that returned nan or inf, or a backend reporting failure.
    Never returned silently: a solve either reaches every requested time or raises
    this (what a fixed-step method cannot see is a large-step error that stays finite:
    see docs/solvers.md, Errors).

    Attributes:
        method: registry name of the method that failed.
        t: the time the solver had reached (a float), or None when unknown.
        cause: a short description of what went wrong.
        budget: True when the solve ran out of its step or evaluation budget.
        finite: True when the solver knows that every value it computed was finite (a
            step-size underflow with finite step sizes, Newton iterations that did not
            converge, an exhausted budget), so that the failure is not ``func``
            returning nan or inf; solve then does not re-run it to look for that.
    """

    def __init__(self, method: str, t: float | None, cause: str, *, budget: bool = False, finite: bool = False):
        self.method = method
        self.t = t
        self.cause = cause
        self.budget = budget
        self.finite = finite or budget
        where = "at an unknown time" if t is None else f"at t={t:.10g}"
        super().__init__(f"{method}: solve stopped {where}: {cause}")
