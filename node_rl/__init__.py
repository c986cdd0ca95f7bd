"""node-rl: neural ODEs with pluggable solvers, and PPO with neural-ODE policies.

``node_rl.solve`` is the one-call ODE solver (``node_rl.solvers`` holds the
registry); ``node_rl.odeint``, ``odeint_adjoint`` and ``odeint_event`` are torchdiffeq's API,
for a one-line switch from it; ``node_rl.LatentODEBlock`` is the encoder -> neural ODE -> decoder
layer the RL side (``node_rl.adapters``) builds its policies from.
"""

from .latent_ode import LatentODEBlock
from .solvers import SolverError, solve
from .solvers.torchdiffeq_api import odeint, odeint_adjoint, odeint_event

__version__ = "0.1.0"

__all__ = ["LatentODEBlock", "SolverError", "odeint", "odeint_adjoint", "odeint_event", "solve", "__version__"]
