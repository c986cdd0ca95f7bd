"""node_rl.ppo: PPO with an MLP or neural-ODE actor-critic, for any supported Gymnasium environment.

    python -m node_rl.ppo                       # NODE-PPO (rk4) on Acrobot-v1 at the paper's budget
    python -m node_rl.ppo --env-id HalfCheetah-v5 --policy mlp

    >>> from node_rl.ppo import PPOConfig, train
    >>> summary = train(PPOConfig(env_id="CartPole-v1", policy="mlp", total_timesteps=50_000, run_dir="runs/cp"))
    >>> summary = train(resumed_config("runs/cp", {"total_timesteps": 100_000}))   # continue it
"""

from .checks import resumed_config
from .config import PAPER_BUDGETS, PRESETS, PPOConfig
from .errors import BadRequest, TrainingStopped
from .trainer import train

__all__ = ["BadRequest", "PAPER_BUDGETS", "PRESETS", "PPOConfig", "TrainingStopped", "resumed_config", "train"]
