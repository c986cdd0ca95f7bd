"""One name per trained model, shared by the trainer's run folders and compare's grid and tables:
``ppo`` for the MLP baseline (``--policy mlp``) and ``node-<solver>`` for NODE-PPO (``node-rk4``,
``node-torchode:tsit5`` ...). It lives in node_rl.ppo because the trainer needs it and must not import
node_rl.compare; compare imports it from here."""

from __future__ import annotations

from typing import Optional

BASELINE = "ppo"


def model_name(policy: str, solver: Optional[str]) -> str:
    """The model a run of ``--policy`` ``policy`` with ``--solver`` ``solver`` trains."""
    return BASELINE if policy == "mlp" else f"node-{solver}"


def folder_name(model: str) -> str:
    return model.replace(":", "-")  # torchode:tsit5 makes a valid folder name on every system
