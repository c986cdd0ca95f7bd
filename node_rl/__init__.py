"""node-rl: neural ODEs with pluggable solvers, and PPO with neural-ODE policies.

``node_rl.solve`` is the one-call ODE solver (``node_rl.solvers`` holds the
registry); ``node_rl.odeint``, ``odeint_adjoint`` and ``odeint_event`` are torchdiffeq's API,
for a one-line switch from it; ``node_rl.LatentODEBlock`` is the encoder -> neural ODE -> decoder
layer the RL side (``node_rl.adapters``) builds its policies from; ``node_rl.load_policy(run_dir)``
gives a trained run's policy for your own control loop.
"""

from typing import TYPE_CHECKING

from .lazy_names import lazy_names

if TYPE_CHECKING:  # what type checkers and the API reference read of the lazy names below: neither runs __getattr__
    from .latent import LatentODEBlock
    from .policy import Policy, load_policy
    from .solvers import SolverError
    from .solvers.solve import solve
    from .solvers.torchdiffeq_api.odeint import odeint, odeint_adjoint, odeint_event

    __version__: str

# Each public name, and the module it comes from. Loaded on first use (PEP 562): torch, the solvers and
# the RL side take seconds to import, and a command's --help (python -m node_rl.ppo --help) needs none of
# them; the core still imports nothing from the RL side until Policy or load_policy is asked for.
_PUBLIC = {
    "LatentODEBlock": ".latent",
    "SolverError": ".solvers", "solve": ".solvers",
    "odeint": ".solvers.torchdiffeq_api.odeint", "odeint_adjoint": ".solvers.torchdiffeq_api.odeint",
    "odeint_event": ".solvers.torchdiffeq_api.odeint",
    "Policy": ".policy", "load_policy": ".policy",
}

__all__ = ["LatentODEBlock", "Policy", "SolverError", "load_policy", "odeint", "odeint_adjoint", "odeint_event",
           "solve", "__version__"]


# ``import node_rl; node_rl.solvers.available()`` worked when the solvers loaded eagerly.
_public_name, _public_dir = lazy_names(__name__, _PUBLIC, globals(), modules=("solvers",))


def __getattr__(name):
    if name == "__version__":
        return _version()
    return _public_name(name)


def __dir__():
    return sorted({*_public_dir(), "__version__"})


def _version() -> str:
    """The installed distribution's version: written once, in pyproject.toml. Read when first asked for, since
    importlib.metadata costs an import that ``from node_rl import odeint`` does not need."""
    import importlib.metadata
    try:
        return importlib.metadata.version("node-rl")
    except importlib.metadata.PackageNotFoundError:  # a checkout on sys.path that was never installed
        return "0+unknown"
