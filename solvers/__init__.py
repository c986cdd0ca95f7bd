"""node_rl.solvers: the method registry and every integrator behind ``node_rl.solve``.

    >>> from node_rl import solvers
    >>> solvers.available()          # every method name
    >>> solvers.info("rk4")          # what it is: order, adaptive, implicit, per_sample, ...

Nothing here imports the RL side of node_rl.
"""

from . import registry as _registry
from . import tableaux
from . import torchdiffeq_backend as _torchdiffeq_backend
from . import torchode_backend as _torchode_backend
from .custom import register
from .errors import SolverError
from .explicit_rk import FIXED_GRID_OPTIONS, FixedGridRK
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
        _registry.add(_registry.Method(info=info_record, integrate=stepper, split=stepper.split))
    for method in _torchdiffeq_backend.methods() + _torchode_backend.methods():
        _registry.add(method)


_register_builtin_methods()

__all__ = ["ButcherTableau", "MethodInfo", "SolveConfig", "SolveStats", "SolverError", "available", "info",
           "register", "solve", "tableaux", "unregister"]
