"""Running a comparison grid (environments x models x seeds) into ``OUT/<env>/<model>/seed-<s>``.

A run that already finished with at least the requested steps is read, not redone;
one that stopped early (Ctrl-C, a crash after a checkpoint) is resumed. A run whose
summary.json cannot be read (corrupt, truncated, edited by hand) counts as unfinished,
with a warning: it is resumed from its checkpoint, which rewrites summary.json (or
trained again when it has no checkpoint, as a run that failed before its first one).

The whole grid is checked before anything trains: every environment id, model name and
seed, and every (environment, model) cell as ``python -m node_rl.ppo`` would check it
(spaces the networks support, solver settings, budget against the batch), so that a typo
in the last environment is not found after the first one's runs have trained.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from ..ppo import BadRequest, PPOConfig, resumed_config, train
from ..ppo.checkpoint import CHECKPOINT
from ..ppo.checks import checked
from ..ppo.envs import check_env_id
from .models import folder_name, model_settings
from .records import read_summary


def run_dir(out: Path, env_id: str, model: str, seed: int) -> Path:
    return Path(out) / env_id / folder_name(model) / f"seed-{seed}"


def _finished(folder: Path, total_timesteps: Optional[int], log, cell: str) -> bool:
    if not (folder / "summary.json").exists():
        return False
    try:
        summary = read_summary(folder)
    except BadRequest as error:
        then = ("resuming from its checkpoint, which rewrites it" if (folder / CHECKPOINT).is_file()
                else "it has no checkpoint, so it is trained again")
        log(f"{cell}: warning: {error}; {then}")
        return False
    planned = summary.get("planned_timesteps")
    return summary["status"] == "finished" and (total_timesteps is None or planned == total_timesteps)


def _new_run(env_id: str, model: str, seed: int, folder: Path, total_timesteps: Optional[int], progress: bool,
             overrides: Optional[dict]) -> PPOConfig:
    return PPOConfig(env_id=env_id, seed=seed, total_timesteps=total_timesteps, run_dir=str(folder),
                     progress=progress, **model_settings(model), **(overrides or {}))


def _once_each(flag: str, values) -> None:
    if not values:
        raise BadRequest(f"{flag} needs at least one value")
    repeated = [value for index, value in enumerate(values) if value in values[:index]]
    if repeated:
        raise BadRequest(f"{flag} gives {', '.join(map(str, dict.fromkeys(repeated)))} more than once")


def check_grid(env_ids, models, seeds, out: Path, total_timesteps: Optional[int] = None,
               overrides: Optional[dict] = None) -> None:
    """BadRequest for the first problem of any run of the grid; nothing is trained or written."""
    for flag, values in (("--env-id", env_ids), ("--models", models), ("--seeds", seeds)):
        _once_each(flag, list(values))
    if any(isinstance(seed, bool) or not isinstance(seed, int) or seed < 0 for seed in seeds):
        raise BadRequest(f"--seeds must be non-negative integers; got {list(seeds)}")
    for model in models:
        model_settings(model)
    for env_id in env_ids:
        check_env_id(env_id)
    for env_id in env_ids:
        for model in models:  # one seed stands for all: seeds change nothing that is checked
            try:
                checked(_new_run(env_id, model, seeds[0], run_dir(out, env_id, model, seeds[0]), total_timesteps,
                                 False, overrides))
            except BadRequest as error:
                raise BadRequest(f"{env_id} {model}: {error}") from None


def run_grid(env_ids, models, seeds, out: Path, total_timesteps: Optional[int] = None, progress: bool = True,
             overrides: Optional[dict] = None, log=print) -> list[Path]:
    """Trains every missing run of the grid; returns all run folders, in grid order.
    BadRequest, before anything trains, for a grid with a run that could not be trained."""
    check_grid(env_ids, models, seeds, out, total_timesteps, overrides)
    folders = []
    for env_id in env_ids:
        for model in models:
            for seed in seeds:
                folder = run_dir(out, env_id, model, seed)
                folders.append(folder)
                cell = f"{env_id} {model} seed {seed}"
                if _finished(folder, total_timesteps, log, cell):
                    log(f"{cell}: finished, read from {folder}")
                    continue
                if (folder / CHECKPOINT).is_file():
                    log(f"{cell}: resuming {folder}")
                    extra = {"total_timesteps": total_timesteps} if total_timesteps else {}
                    train(resumed_config(str(folder), {"progress": progress, **extra}))
                    continue
                log(f"{cell}: training into {folder}")
                train(_new_run(env_id, model, seed, folder, total_timesteps, progress, overrides))
    return folders
