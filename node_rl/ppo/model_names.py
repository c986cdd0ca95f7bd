"""One name per trained model, shared by the trainer's run folders and compare's grid and tables:
``ppo`` for the MLP baseline (``--policy mlp``) and ``node-<solver>`` for NODE-PPO (``node-rk4``,
``node-torchode:tsit5`` ...), with any registered solver, and the ``PPOConfig`` fields each name stands for.
It lives in node_rl.ppo because the trainer needs it and must not import node_rl.compare; compare imports it
from here."""

from __future__ import annotations

from typing import Optional

from .outcomes import BadRequest

BASELINE = "ppo"


def model_name(policy: str, solver: Optional[str]) -> str:
    """The model a run of ``--policy`` ``policy`` with ``--solver`` ``solver`` trains."""
    return BASELINE if policy == "mlp" else f"node-{solver}"


def folder_name(model: str) -> str:
    return model.replace(":", "-")  # torchode:tsit5 makes a valid folder name on every system


def model_settings(model: str) -> dict:
    """The ``PPOConfig`` fields a model name stands for; BadRequest for a name that is neither form."""
    if model == BASELINE:
        return {"policy": "mlp"}
    if model.startswith("node-") and len(model) > len("node-"):
        from .. import solvers
        method = model[len("node-"):]
        try:
            solvers.info(method)
        except ValueError as error:
            raise BadRequest(f"model {model!r}: {error}") from None
        return {"policy": "node", "solver": method}
    if model == "mlp":  # --policy mlp's name; one name per model keeps tables and folders unambiguous
        raise BadRequest(f"unknown model 'mlp': the MLP baseline is called {BASELINE!r} here; models are "
                         f"{BASELINE!r} and 'node-<solver>' (e.g. node-rk4, node-euler, node-dopri5)")
    raise BadRequest(f"unknown model {model!r}; models are {BASELINE!r} and 'node-<solver>' "
                     "(e.g. node-rk4, node-euler, node-dopri5)")


def model_of(config: dict) -> str:
    """The model name of a run from its config.json."""
    return model_name(config["policy"], config.get("solver"))
