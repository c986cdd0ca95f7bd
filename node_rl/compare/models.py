"""Model names of a comparison: ``ppo`` (the MLP baseline) and ``node-<method>`` for NODE-PPO with any
registered solver (``node-rk4``, ``node-euler``, ``node-dopri5``, ``node-torchode:tsit5`` ...)."""

from __future__ import annotations

from ..ppo.outcomes import BadRequest
from ..ppo.model_names import BASELINE, folder_name, model_name

__all__ = ["BASELINE", "folder_name", "model_of", "model_settings"]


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
