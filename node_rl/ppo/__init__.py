"""node_rl.ppo: PPO with an MLP or neural-ODE actor-critic, for any supported Gymnasium environment.

    python -m node_rl.ppo                       # NODE-PPO (rk4) on Acrobot-v1 at the paper's budget
    python -m node_rl.ppo --env-id HalfCheetah-v5 --policy mlp

    >>> from node_rl.ppo import PPOConfig, train
    >>> summary = train(PPOConfig(env_id="CartPole-v1", policy="mlp", total_timesteps=50_000, run_dir="runs/cp"))
    >>> summary = train(resumed_config("runs/cp", {"total_timesteps": 100_000}))   # continue it
"""

from typing import TYPE_CHECKING

from ..lazy_names import lazy_names
from .config import PAPER_BUDGETS, PRESETS, PPOConfig
from .outcomes import BadRequest, TrainingStopped, TrainingSummary

if TYPE_CHECKING:  # what type checkers and the API reference read of the lazy names below
    from .checks import resumed_config
    from .session import TrainingCallback
    from .trainer import train

__all__ = ["BadRequest", "PAPER_BUDGETS", "PRESETS", "PPOConfig", "TrainingCallback", "TrainingStopped",
           "TrainingSummary",
           "resumed_config", "train"]

# The trainer's names load on first use (PEP 562): they import torch and gymnasium, which the config and the
# command line's --help do not need.
_TRAINER = {"train": ".trainer", "resumed_config": ".checks", "TrainingCallback": ".session"}


__getattr__, __dir__ = lazy_names(__name__, _TRAINER, globals())
