"""Running a comparison grid (environments x models x seeds) into ``OUT/<env>/<model>/seed-<s>``.

A run that already finished with at least the requested steps is read, not redone;
one that stopped early (Ctrl-C, a crash after a checkpoint) is resumed.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

from ..ppo import PPOConfig, resumed_config, train
from .models import folder_name, model_settings


def run_dir(out: Path, env_id: str, model: str, seed: int) -> Path:
    return Path(out) / env_id / folder_name(model) / f"seed-{seed}"


def _finished(folder: Path, total_timesteps: Optional[int]) -> bool:
    summary_file = folder / "summary.json"
    if not summary_file.is_file():
        return False
    summary = json.loads(summary_file.read_text())
    planned = summary.get("planned_timesteps")
    return summary.get("status") == "finished" and (total_timesteps is None or planned == total_timesteps)


def run_grid(env_ids, models, seeds, out: Path, total_timesteps: Optional[int] = None, progress: bool = True,
             overrides: Optional[dict] = None, log=print) -> list[Path]:
    """Trains every missing run of the grid; returns all run folders, in grid order."""
    for model in models:
        model_settings(model)  # every name is checked before anything trains
    folders = []
    for env_id in env_ids:
        for model in models:
            for seed in seeds:
                folder = run_dir(out, env_id, model, seed)
                folders.append(folder)
                if _finished(folder, total_timesteps):
                    log(f"{env_id} {model} seed {seed}: finished, read from {folder}")
                    continue
                if (folder / "checkpoint.pt").is_file():
                    log(f"{env_id} {model} seed {seed}: resuming {folder}")
                    extra = {"total_timesteps": total_timesteps} if total_timesteps else {}
                    train(resumed_config(str(folder), {"progress": progress, **extra}))
                    continue
                log(f"{env_id} {model} seed {seed}: training into {folder}")
                train(PPOConfig(env_id=env_id, seed=seed, total_timesteps=total_timesteps, run_dir=str(folder),
                                progress=progress, **model_settings(model), **(overrides or {})))
    return folders
