"""node_rl.solvers: the method registry and every integrator behind ``node_rl.solve``.

    >>> from node_rl import solvers
    >>> solvers.available()          # every method name
    >>> solvers.info("rk4")          # what it is: order, adaptive, implicit, per_sample, ...

The core is this folder: ``solve`` (the entry), ``registry``, ``validation``, ``stats``, ``errors``,
``custom`` (``register``), ``events``, ``adjoint``, ``rowwise``, ``diagnosis`` and ``adaptive_methods`` (the
in-house dopri5, bosh3 and tsit5, and what they leave to torchdiffeq). The methods live in
families: ``explicit/`` (Runge-Kutta tableaux, the fixed-grid and adaptive steppers), ``implicit/`` (Newton, Jacobians,
Krylov and the stiff methods), ``backends/`` (torchdiffeq, torchode, scipy) and ``torchdiffeq_api/``
(``node_rl.odeint``). ``builtin_methods`` registers them; those of other libraries and the implicit
ones load on first use, so importing this package costs little beyond torch. docs/architecture.md draws
the layers. Nothing here imports the RL side of node_rl (an import-linter contract in pyproject.toml).
"""

from .builtin_methods import register_builtin_methods
from .custom import register
from .errors import SolverError
from .events import Event
from .explicit import tableaux
from .explicit.tableaux import ButcherTableau
from .registry import MethodInfo, SolveConfig, available, info, unregister
from .solve import solve
from .stats import EventRecord, SolveStats

# The in-house explicit methods now; torchdiffeq's, torchode's, scipy's and the implicit ones when first asked
# for (builtin_methods says why).
register_builtin_methods()

__all__ = ["ButcherTableau", "Event", "EventRecord", "MethodInfo", "SolveConfig", "SolveStats", "SolverError",
           "available", "info", "register", "solve", "tableaux", "unregister"]
