"""node-rl: neural ODEs with pluggable solvers, and PPO with neural-ODE policies.

``node_rl.solve`` is the one-call ODE solver (``node_rl.solvers`` holds the
registry); the RL side builds on it.
"""

from .solvers import SolverError, solve

__version__ = "0.1.0"

__all__ = ["SolverError", "solve", "__version__"]
