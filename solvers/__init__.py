"""node_rl.solvers: the method registry and every integrator behind ``node_rl.solve``.

    >>> from node_rl import solvers
    >>> solvers.available()          # every method name
    >>> solvers.info("rk4")          # what it is: order, adaptive, implicit, per_sample, ...

The core is this folder: ``solve`` (the entry), ``registry``, ``validation``, ``stats``, ``errors``,
``custom`` (``register``), ``events``, ``adjoint``, ``rowwise``, ``diagnosis`` and ``adaptive_methods`` (the
in-house dopri5, bosh3 and tsit5, and what they leave to torchdiffeq). The methods live in
families: ``explicit/`` (Runge-Kutta tableaux, the fixed-grid and adaptive steppers), ``implicit/`` (Newton, Jacobians,
Krylov and the stiff methods), ``backends/`` (torchdiffeq, torchode, scipy) and ``torchdiffeq_api/``
(``node_rl.odeint``). docs/architecture.md draws the layers. Nothing here imports the RL side of
node_rl (an import-linter contract in pyproject.toml).
"""

from . import adaptive_methods
from . import registry as _registry
from .backends import scipy_backend as _scipy_backend
from .backends import torchdiffeq_backend as _torchdiffeq_backend
from .backends import torchode_backend as _torchode_backend
from .custom import register
from .errors import SolverError
from .events import Event, EventRecord
from .explicit import tableaux
from .explicit.runge_kutta import FIXED_GRID_OPTIONS, FixedGridRK, split_fixed_grid
from .explicit.tableaux import ButcherTableau
from .implicit import esdirk_tableaux
from .implicit import tableaux as implicit_tableaux
from .implicit.adaptive import DEFAULT_MAX_STEPS as IMPLICIT_MAX_STEPS
from .implicit.esdirk import ESDIRK_OPTIONS, Esdirk
from .implicit.fixed import FIXED_IMPLICIT_OPTIONS, FixedStepImplicit
from .implicit.radau import RADAU_OPTIONS, Radau5
from .registry import MethodInfo, SolveConfig, available, info, unregister
from .solve import solve
from .stats import SolveStats


def _register_builtin_methods() -> None:
    in_house = {
        "euler": (tableaux.EULER, "forward Euler, 1 stage"),
        "midpoint": (tableaux.MIDPOINT, "explicit midpoint, 2 stages"),
        "rk4": (tableaux.RK4, "classical Runge-Kutta 4, 4 stages (the paper's eq. 12-16)"),
    }
    for name, (tableau, description) in in_house.items():
        stepper = FixedGridRK(tableau)
        info_record = MethodInfo(name=name, backend="node_rl", order=tableau.order, adaptive=False,
                                 options=FIXED_GRID_OPTIONS, description=description)
        _registry.add(_registry.Method(info=info_record, integrate=stepper, split=split_fixed_grid,
                                       final=stepper.final))
    for method in (_torchdiffeq_backend.methods() + _torchode_backend.methods() + _implicit_methods()
                   + _scipy_backend.methods()):
        _registry.add(method)
    # The adaptive pairs, each with torchdiffeq's own method (if it has one) for what the stepper does not serve.
    for name in adaptive_methods.PAIRS:
        fallback = _registry.get(f"torchdiffeq:{name}") if f"torchdiffeq:{name}" in _registry.available() else None
        _registry.add(adaptive_methods.in_house_method(name, fallback))


def _implicit_methods() -> list:
    fixed = {
        "backward_euler": (implicit_tableaux.BACKWARD_EULER, True, "backward Euler: fixed step, first order, L-stable"),
        "implicit_midpoint": (implicit_tableaux.IMPLICIT_MIDPOINT, False,
                              "implicit midpoint: fixed step, second order, A-stable (not L-stable)"),
    }
    methods = []
    for name, (tableau, l_stable, description) in fixed.items():
        integrator = FixedStepImplicit(tableau)
        info_record = MethodInfo(name=name, backend="node_rl", order=tableau.order, adaptive=False, implicit=True,
                                 l_stable=l_stable, options=FIXED_IMPLICIT_OPTIONS, description=description)
        methods.append(_registry.Method(info=info_record, integrate=integrator, backsolve=integrator.backsolve,
                                        split=split_fixed_grid))
    adaptive = {
        "radau5": (Radau5(), 5, RADAU_OPTIONS,
                   "Radau IIA order 5: adaptive, L-stable, each batch row with its own step"),
        "kvaerno5": (Esdirk(esdirk_tableaux.KVAERNO5), 5, ESDIRK_OPTIONS,
                     "Kvaerno 5(4) ESDIRK, 7 stages: adaptive, L-stable, one D x D system per stage, "
                     "each batch row with its own step"),
        "kvaerno3": (Esdirk(esdirk_tableaux.KVAERNO3), 3, ESDIRK_OPTIONS,
                     "Kvaerno 3(2) ESDIRK, 4 stages: adaptive, L-stable, one D x D system per stage, "
                     "each batch row with its own step"),
    }
    for name, (integrator, order, options, description) in adaptive.items():
        info_record = MethodInfo(name=name, backend="node_rl", order=order, adaptive=True, implicit=True,
                                 per_sample=True, l_stable=True, options=options,
                                 budget=("max_steps", IMPLICIT_MAX_STEPS), description=description)
        methods.append(_registry.Method(info=info_record, integrate=integrator, backsolve=integrator.backsolve))
    return methods


_register_builtin_methods()

__all__ = ["ButcherTableau", "Event", "EventRecord", "MethodInfo", "SolveConfig", "SolveStats", "SolverError",
           "available", "info", "register", "solve", "tableaux", "unregister"]
