"""Running a request that is already checked: the method itself, or one of the adjoints around it, with a
failure caused by ``func`` named as such. ``solve`` checks and then comes here; so do the event location
(``events``), which solves again between scan points, and ``LatentODEBlock``, which checks once when it is
built and solves at every forward pass."""

from __future__ import annotations

from .adjoint import backsolve, checkpointed
from .diagnosis import explained
from .errors import SolverError
from .registry import Method, SolveConfig


def run_final(method: Method, func, y0, t, config: SolveConfig, adjoint, params):
    """Like ``run_checked``, but only the state at ``t[-1]``: ``(y, stats)``."""
    if adjoint is None and method.final is not None:
        try:
            return method.final(func, y0, t, config)
        except SolverError as error:
            _raise_explained(error, method, func, y0, t, config)
    ys, stats = run_checked(method, func, y0, t, config, adjoint, params)
    return ys[-1], stats


def run_checked(method: Method, func, y0, t, config: SolveConfig, adjoint, params):
    """The solve itself, for a request already checked; ``(ys, stats)``.

    Callers that check once and solve many times (``LatentODEBlock``) come in here.
    A failure caused by ``func`` returning nan or inf is named as such (``diagnosis``).
    """
    try:
        if adjoint == "backsolve":
            return backsolve(method, func, y0, t, config, params)
        if adjoint == "checkpoint":
            return checkpointed(method, func, y0, t, config)
        return method.integrate(func, y0, t, config)
    except SolverError as error:
        _raise_explained(error, method, func, y0, t, config)


def _raise_explained(error: SolverError, method: Method, func, y0, t, config: SolveConfig):
    better = explained(error, method.integrate, func, y0, t, config)
    if better is error:
        raise error
    raise better from error
