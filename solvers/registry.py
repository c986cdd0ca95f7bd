"""The method registry: every integrator node-rl can run, by name.

A method is an ``integrate`` function plus a :class:`MethodInfo` record. The
public ``solve`` looks the name up here, checks the request against the record
(options, adjoint mode), and calls ``integrate``. The built-in methods are declared
when ``node_rl.solvers`` is imported (``builtin_methods``); users add their own with
:func:`register`.

A method whose module is slow to import (another library's: torchdiffeq, torchode and
scipy take most of a second each; the stiff methods, which load scipy's LAPACK) is
declared by a :class:`Provider`: the names it serves and a ``load`` that imports the
module and builds them, called when one of those names is first asked for. A listing
(``available()``) or an unknown name loads every provider, so what is registered never
depends on what was asked before.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from typing import Callable, Optional

import torch

from .stats import SolveStats

ADJOINT_MODES = (None, "backsolve", "checkpoint")


@dataclass(frozen=True)
class SolveConfig:
    """What an ``integrate`` function receives besides ``func``, ``y0`` and ``t``.

    ``options`` holds only keys the method declared in ``MethodInfo.options``.
    """

    method: str
    rtol: float
    atol: float
    step_size: Optional[float]
    options: dict = field(default_factory=dict)


# integrate(func, y0, t, config) -> ys of shape (len(t), *y0.shape), and stats
Integrate = Callable[[Callable, torch.Tensor, torch.Tensor, SolveConfig], tuple[torch.Tensor, SolveStats]]


@dataclass(frozen=True)
class MethodInfo:
    """What a method is and what it can do.

    Attributes:
        name: registry name, e.g. ``"rk4"`` or ``"torchdiffeq:dopri5"``.
        backend: ``"node_rl"``, ``"torchdiffeq"``, ``"torchode"``, ``"scipy"`` or ``"user"``.
        order: order of accuracy of the solution (0 where it varies).
        adaptive: the step size is chosen by an error estimate (rtol/atol apply).
        implicit: stage equations are solved by Newton's method; suited to stiff problems.
        per_sample: each batch row steps with its own step size; stats are per-row tensors.
        l_stable: for implicit methods, whether the method is L-stable (stiff modes are
            damped to zero in one long step); None where not stated.
        adjoint_modes: the ``adjoint=`` values this method supports.
        options: the keys this method accepts in ``options=``.
        time_gradient_modes: the adjoint modes under which gradients reach ``t``.
        description: one line for listings and docs.
        budget: ``(option, default)`` for an adaptive method: the option that bounds its
            work (attempted steps or evaluations of ``func``) and the bound it has when the
            option is not given; running out raises ``SolverError``. None for fixed-step
            methods, whose work is set by the grid.
    """

    name: str
    backend: str
    order: int
    adaptive: bool
    implicit: bool = False
    per_sample: bool = False
    l_stable: Optional[bool] = None
    adjoint_modes: tuple = ADJOINT_MODES
    options: tuple = ()
    time_gradient_modes: tuple = ()
    description: str = ""
    budget: Optional[tuple] = None


@dataclass(frozen=True)
class Method:
    info: MethodInfo
    integrate: Integrate
    # A backend's own O(1)-memory adjoint, used instead of the generic one when set:
    # backsolve(func, y0, t, config, adjoint_params) -> (ys, stats)
    backsolve: Optional[Callable] = None
    # For checkpointing: split(times, config) -> for each output interval a list of
    # (ta, tb, config) pieces whose solves chain to the solve of that interval
    # (fixed grids split between steps). Without it, each interval is one piece.
    split: Optional[Callable] = None
    # final(func, y0, t, config) -> (y at t[-1], stats): the last state only, for callers
    # that need nothing else (LatentODEBlock); None means integrate(...)[0][-1].
    final: Optional[Callable] = None


@dataclass(frozen=True)
class Provider:
    """Methods built on first use: ``load()`` imports their module and returns them. They are the ``names``
    declared, and every name that starts with ``prefix`` (for a library whose list is its own)."""

    load: Callable[[], list]
    names: tuple = ()
    prefix: Optional[str] = None

    def provides(self, name: str) -> bool:
        return name in self.names or (self.prefix is not None and name.startswith(self.prefix))


_METHODS: dict[str, Method] = {}
_PENDING: list[Provider] = []


def provide(load: Callable[[], list], *, names: tuple = (), prefix: Optional[str] = None) -> None:
    """Declares the methods ``load()`` builds, to be loaded when one of them is first asked for."""
    _PENDING.append(Provider(load, tuple(names), prefix))


def pending() -> tuple:
    """The providers not loaded yet."""
    return tuple(_PENDING)


def _load(wanted: Callable[[Provider], bool]) -> None:
    for provider in [p for p in _PENDING if wanted(p)]:
        if provider not in _PENDING:
            continue  # loaded meanwhile, by a load that asked for one of its methods
        methods = provider.load()  # an ImportError leaves the provider pending, and says so at the next use too
        _PENDING.remove(provider)
        for method in methods:
            add(method)


def _load_for(name: str) -> None:
    _load(lambda provider: provider.provides(name))


def load_all() -> None:
    """Loads every pending provider (a listing needs them all)."""
    _load(lambda provider: True)


def add(method: Method, *, replace: bool = False) -> None:
    """Put a fully built :class:`Method` in the registry (used by the backends)."""
    name = method.info.name
    if not isinstance(name, str) or not name or name != name.strip():
        raise ValueError(f"method name must be a non-empty string without surrounding spaces, got {name!r}")
    _load_for(name)  # a built-in declared under this name is registered first, so that it is never replaced
    if name in _METHODS:
        if _METHODS[name].info.backend != "user":
            raise ValueError(f"{name!r} is a built-in {_METHODS[name].info.backend} method and cannot be replaced")
        if not replace:
            raise ValueError(f"method {name!r} is already registered; pass replace=True to override it")
    bad = [mode for mode in method.info.adjoint_modes if mode not in ADJOINT_MODES]
    if bad:
        raise ValueError(f"unknown adjoint modes {bad}; allowed: {list(ADJOINT_MODES)}")
    _METHODS[name] = method


def get(name: str) -> Method:
    """The registered method called ``name``; ValueError listing what exists otherwise."""
    if not isinstance(name, str):
        raise TypeError(f"method must be a string naming a registered method, got {type(name).__name__}")
    method = _METHODS.get(name)
    if method is None:
        _load_for(name)
        method = _METHODS.get(name)
    if method is None:
        load_all()
        method = _METHODS.get(name)
    if method is None:
        close = close_names(name)
        hint = f" Did you mean {', '.join(map(repr, close))}?" if close else ""
        raise ValueError(f"unknown method {name!r}.{hint} Available methods: {', '.join(available())}")
    return method


def close_names(name: str) -> list[str]:
    """Up to three registered names close to ``name``, ignoring case ('RK4' -> 'rk4')."""
    load_all()
    by_lower: dict[str, list[str]] = {}
    for registered in _METHODS:
        by_lower.setdefault(registered.lower(), []).append(registered)
    close = difflib.get_close_matches(name.lower(), by_lower, n=3)
    return [registered for lower in close for registered in by_lower[lower]][:3]


def unregister(name: str) -> None:
    """Removes a method added with ``register`` (built-in methods stay)."""
    method = get(name)
    if method.info.backend != "user":
        raise ValueError(f"{name!r} is a built-in {method.info.backend} method and cannot be removed")
    del _METHODS[name]


def available() -> list[str]:
    """Names of every registered method, sorted."""
    load_all()
    return sorted(_METHODS)


def info(name: str) -> MethodInfo:
    """The :class:`MethodInfo` record of a registered method."""
    return get(name).info
