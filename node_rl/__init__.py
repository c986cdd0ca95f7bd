"""node-rl: neural ODEs with pluggable solvers, and PPO with neural-ODE policies.

``node_rl.solve`` is the one-call ODE solver (``node_rl.solvers`` holds the
registry); ``node_rl.odeint``, ``odeint_adjoint`` and ``odeint_event`` are torchdiffeq's API,
for a one-line switch from it; ``node_rl.LatentODEBlock`` is the encoder -> neural ODE -> decoder
layer the RL side (``node_rl.adapters``) builds its policies from; ``node_rl.load_policy(run_dir)``
gives a trained run's policy for your own control loop.
"""

from .latent_ode import LatentODEBlock
from .solvers import SolverError, solve
from .solvers.torchdiffeq_api.odeint import odeint, odeint_adjoint, odeint_event

__version__ = "0.1.0"

__all__ = ["LatentODEBlock", "Policy", "SolverError", "load_policy", "odeint", "odeint_adjoint", "odeint_event",
           "solve", "__version__"]


def __getattr__(name):
    # The policy side imports the PPO trainer and gymnasium: loaded on first use, so that
    # ``import node_rl`` for the solvers stays light (and the core imports nothing from the RL side).
    if name in ("Policy", "load_policy"):
        from . import policy
        return getattr(policy, name)
    raise AttributeError(f"module 'node_rl' has no attribute {name!r}")
