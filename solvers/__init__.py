"""node_rl.solvers: the method registry and every integrator behind ``node_rl.solve``.

    >>> from node_rl import solvers
    >>> solvers.available()          # every method name
    >>> solvers.info("rk4")          # what it is: order, adaptive, implicit, per_sample, ...

Nothing here imports the RL side of node_rl.
"""

from . import registry as _registry
from . import implicit_tableaux, tableaux
from . import torchdiffeq_backend as _torchdiffeq_backend
from . import scipy_backend as _scipy_backend
from . import torchode_backend as _torchode_backend
from .custom import register
from .errors import SolverError
from .explicit_rk import FIXED_GRID_OPTIONS, FixedGridRK, split_fixed_grid
from .implicit_fixed import FIXED_IMPLICIT_OPTIONS, FixedStepImplicit
from .radau import DEFAULT_MAX_STEPS as RADAU_MAX_STEPS
from .radau import RADAU_OPTIONS, Radau5
from .registry import MethodInfo, SolveConfig, available, info, unregister
from .solve import solve
from .stats import SolveStats
from .tableaux import ButcherTableau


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


def _implicit_methods() -> list:
    fixed = {
        "backward_euler": (implicit_tableaux.BACKWARD_EULER, "backward Euler: fixed step, first order, L-stable"),
        "implicit_midpoint": (implicit_tableaux.IMPLICIT_MIDPOINT,
                              "implicit midpoint: fixed step, second order, A-stable (not L-stable)"),
    }
    methods = []
    for name, (tableau, description) in fixed.items():
        integrator = FixedStepImplicit(tableau)
        info_record = MethodInfo(name=name, backend="node_rl", order=tableau.order, adaptive=False, implicit=True,
                                 options=FIXED_IMPLICIT_OPTIONS, description=description)
        methods.append(_registry.Method(info=info_record, integrate=integrator, backsolve=integrator.backsolve,
                                        split=split_fixed_grid))
    radau = Radau5()
    info_record = MethodInfo(name="radau5", backend="node_rl", order=5, adaptive=True, implicit=True,
                             per_sample=True, options=RADAU_OPTIONS, budget=("max_steps", RADAU_MAX_STEPS),
                             description="Radau IIA order 5: adaptive, L-stable, each batch row with its own step")
    methods.append(_registry.Method(info=info_record, integrate=radau, backsolve=radau.backsolve))
    return methods


_register_builtin_methods()

__all__ = ["ButcherTableau", "MethodInfo", "SolveConfig", "SolveStats", "SolverError", "available", "info",
           "register", "solve", "tableaux", "unregister"]
