"""What a training budget comes to, said once at the start: a budget that is not a whole number of
updates trains fewer steps than asked, and a resume of a finished run has nothing left to train."""

from __future__ import annotations

from typing import Optional

from .config import PPOConfig


def _plural(count: int, word: str) -> str:
    return f"{count:,} {word}" if count == 1 else f"{count:,} {word}s"


def rounding_notice(config: PPOConfig) -> Optional[str]:
    """The one line that says a budget is rounded down to whole updates; None when nothing is rounded."""
    if config.total_timesteps % config.batch_size == 0:
        return None
    updates = config.num_iterations
    return (f"--total-timesteps {config.total_timesteps:,} is not a whole number of {config.batch_size:,}-step "
            f"updates ({_plural(config.num_envs, 'env')} x {_plural(config.num_steps, 'step')}): training "
            f"{config.steps_to_train:,} steps ({_plural(updates, 'update')})")


def is_finished(config: PPOConfig, state: dict) -> bool:
    """The checkpoint has trained every update of the (resumed) budget."""
    return state["iteration"] >= config.num_iterations


def nothing_to_train_notice(run_dir, config: PPOConfig, state: dict) -> str:
    more = (state["iteration"] + 1) * config.batch_size
    return (f"nothing to train: {run_dir} is finished at {state['global_step']:,} steps; pass a larger "
            f"--total-timesteps (at least {more:,} for one more update)")
