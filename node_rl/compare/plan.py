"""A comparison grid as planned (environments x models x seeds into ``OUT/<env>/<model>/seed-<s>``): the
whole grid checked before anything trains, each run's folder and config, and what its folder holds now.

The whole grid is checked before anything trains: every environment id, model name and
seed, and every (environment, model) cell as ``python -m node_rl.ppo`` would check it
(spaces the networks support, solver settings, budget against the batch), so that a typo
in the last environment is not found after the first one's runs have trained.

A run that already finished with at least the requested steps is read, not redone;
one that stopped early (Ctrl-C, a crash after a checkpoint, a killed driver) is resumed.
A run whose summary.json cannot be read (corrupt, truncated, edited by hand) counts as
unfinished, with a warning: it is resumed from its checkpoint, which rewrites
summary.json (or trained again when it has no checkpoint, as a run that failed before
its first one). A run that diverged stays failed, with its reason: training it again
would diverge again; delete its folder to train it afresh.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import NamedTuple, Optional

from ..ppo import BadRequest, PPOConfig
from ..ppo.checkpoint import CHECKPOINT
from ..ppo.checks import checked
from ..ppo.envs import check_env_id
from ..ppo.checks import NODE_ONLY
from ..ppo.run_files import check_no_linked_folders, read_json_object
from ..ppo.size_bounds import COUNT_CAPS
from ..ppo.outcomes import RunStatus
from ..ppo.wording import only_apply
from ..ppo.model_names import BASELINE, folder_name
from .run_records import read_summary
from .settings import learning_settings
from .variants import canonical, parse_model
from .worker import RunTask


# The longest file name, in bytes, where the file system will not say (Linux's, macOS's and NTFS's limit).
DEFAULT_NAME_MAX = 255


def run_dir(out: Path, env_id: str, model: str, seed: int) -> Path:
    return Path(out) / env_id / folder_name(model) / f"seed-{seed}"


def name_max(out: Path) -> int:
    """The longest file name, in bytes, that the file system ``out`` is (or would be) on allows."""
    existing = Path(out).absolute()
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    try:
        limit = os.pathconf(existing, "PC_NAME_MAX")
    except (AttributeError, ValueError, OSError):  # no pathconf (Windows), or a file system that does not say
        return DEFAULT_NAME_MAX
    return limit if limit > 0 else DEFAULT_NAME_MAX


def _shown(name: str, width: int = 60) -> str:
    return name if len(name) <= width else f"{name[:width - 3]}..."


def check_folder_names(env_ids, models, seeds, out: Path) -> None:
    """BadRequest for a run whose folder would have a name longer than the file system allows (a variant of
    many settings: ``node-rk4@...`` of 537 characters), before anything trains.

    Such a variant is refused, not given a short folder name (a hash, with config.json keeping the full
    one): the folder name is the variant's identity everywhere (``variants.py``), so that a grid finds,
    resumes and checks a run by its path alone, and a person reads the model off the path; a short name
    would need a lookup in every run's config.json to know which folder is which model."""
    limit = name_max(out)
    longest_seed = max(seeds, key=lambda seed: len(str(seed)))
    for env_id in env_ids:
        for model in models:
            for part in run_dir(out, env_id, model, longest_seed).relative_to(out).parts:
                size = len(os.fsencode(part))
                if size <= limit:
                    continue
                what, fix = (("the variant's folder name", "give the variant fewer settings")
                             if part == folder_name(model) else
                             (f"the folder name {_shown(part, 40)!r}", "use an environment id with a shorter name"))
                raise BadRequest(f"{env_id} {_shown(model)}: {what} would be {size:,} bytes long, more than the "
                                 f"{limit} that a file name may have under --out {out}; {fix}")


@dataclass(frozen=True, eq=False)  # each run is itself (a dict key), whatever its config holds
class GridRun:
    """One run of the grid, as planned: where it lives, its budget, and the config a new run gets."""
    env_id: str
    model: str
    seed: int
    config: PPOConfig  # run_dir is the run's folder
    budget: int  # the steps it trains to (resolved: --total-timesteps, else the paper's or the preset's)
    budget_given: bool  # --total-timesteps was given
    steps_to_train: int  # the resolved config's: the budget in whole updates, what the trainer trains
    overrides: dict  # the run's settings beyond env and seed: the model's, the grid's --set and launch flags

    @property
    def folder(self) -> Path:
        return Path(self.config.run_dir)

    @property
    def cell(self) -> str:
        return f"{self.env_id} {self.model} seed {self.seed}"

    def task(self, attempt: int = 1) -> RunTask:
        return RunTask(self.config, attempt, self.budget_given, dict(self.overrides))


@dataclass
class GridResult:
    finished: list  # GridRun, in grid order
    failed: dict  # GridRun -> the reason
    interrupted: bool = False  # a stop request ended the grid before every run was done


def run_settings(model: str, overrides: Optional[dict]) -> dict:
    """The PPOConfig fields of a model's runs beyond env, seed and budget: the grid's settings (``--set``,
    the launch flags; those of the neural-ODE torso only for NODE models), then the model's own, which win
    (a variant is the more specific)."""
    variant = parse_model(model)
    shared = {name: value for name, value in (overrides or {}).items()
              if not (name in NODE_ONLY and variant.base == BASELINE)}
    return {**shared, **variant.run_settings()}


def _new_run(env_id: str, model: str, seed: int, folder: Path, total_timesteps: Optional[int], progress: bool,
             overrides: Optional[dict]) -> PPOConfig:
    return PPOConfig(env_id=env_id, seed=seed, total_timesteps=total_timesteps, run_dir=str(folder),
                     progress=progress, **run_settings(model, overrides))


def _check_node_settings_apply(models, overrides: dict) -> None:
    """A NODE setting given to the whole grid must reach a model: with only ppo it would be ignored."""
    node_settings = [name for name in overrides if name in NODE_ONLY]
    if node_settings and all(parse_model(model).base == BASELINE for model in models):
        raise BadRequest(f"--set {only_apply(node_settings)} "
                         "to NODE models (node-<solver>), and the grid has none")


def _once_each(flag: str, values) -> None:
    if not values:
        raise BadRequest(f"{flag} needs at least one value")
    repeated = [value for index, value in enumerate(values) if value in values[:index]]
    if repeated:
        raise BadRequest(f"{flag} gives {', '.join(map(str, dict.fromkeys(repeated)))} more than once")


def check_grid(env_ids, models, seeds, out: Path, total_timesteps: Optional[int] = None,
               overrides: Optional[dict] = None) -> dict:
    """BadRequest for the first problem of any run of the grid; nothing is trained or written.
    Returns each (environment, model)'s resolved config (that of its first seed)."""
    models = canonical(models)  # an unknown model is refused here; two spellings of one variant are one
    for flag, values in (("--env-id", env_ids), ("--models", models), ("--seeds", seeds)):
        _once_each(flag, list(values))
    if any(isinstance(seed, bool) or not isinstance(seed, int) or seed < 0 for seed in seeds):
        raise BadRequest(f"--seeds must be non-negative integers; got {list(seeds)}")
    most, why = COUNT_CAPS["seed"]  # one seed stands for all in the checks below: each is bounded here
    if max(seeds) > most:
        raise BadRequest(f"--seeds must be at most {most:,} ({why}); got {max(seeds):,}")
    _check_node_settings_apply(models, overrides or {})
    for env_id in env_ids:
        check_env_id(env_id)
    check_folder_names(env_ids, models, seeds, out)
    # The device is the workers' to have (a GPU on the cluster's nodes): the driver checks on the CPU.
    overrides = {**(overrides or {}), "device": "cpu"}
    resolved = {}
    for env_id in env_ids:
        for model in models:  # one seed stands for all: seeds change nothing that is checked
            try:
                config, _, _ = checked(_new_run(env_id, model, seeds[0], run_dir(out, env_id, model, seeds[0]),
                                                total_timesteps, False, overrides))
            except BadRequest as error:
                raise BadRequest(f"{env_id} {model}: {error}") from None
            resolved[env_id, model] = config
    return resolved


def plan_grid(env_ids, models, seeds, out: Path, total_timesteps: Optional[int] = None, progress: bool = True,
              overrides: Optional[dict] = None) -> list[GridRun]:
    """Every run of the grid, in grid order (BadRequest, before anything trains, for one that could not be
    trained, or whose folder holds a run of other settings)."""
    models = canonical(models)
    resolved = check_grid(env_ids, models, seeds, out, total_timesteps, overrides)
    runs = [GridRun(env_id, model, seed,
                    _new_run(env_id, model, seed, run_dir(out, env_id, model, seed), total_timesteps, progress,
                             overrides),
                    resolved[env_id, model].total_timesteps, total_timesteps is not None,
                    resolved[env_id, model].steps_to_train,
                    run_settings(model, overrides))
            for env_id in env_ids for model in models for seed in seeds]
    for run in runs:
        check_no_linked_folders(out, run.folder)
        check_held_settings(run.folder, resolved[run.env_id, run.model])
    return runs


class Held(str, Enum):
    """What a run's folder holds when the grid starts (a str, so that it compares equal to a run outcome's
    status: "finished", "failed")."""
    FINISHED = "finished"
    FAILED = "failed"  # it diverged: training it again would diverge again
    TO_TRAIN = "to train"  # nothing yet, or a run to resume


class FolderState(NamedTuple):
    held: Held
    reason: Optional[str] = None  # why a failed run failed


def folder_state(run: GridRun, log) -> FolderState:
    """What the run's folder holds now: finished, failed (with the reason), or a run to train or resume."""
    folder = run.folder
    if not (folder / "summary.json").exists():
        return FolderState(Held.TO_TRAIN)
    try:
        summary = read_summary(folder)
    except BadRequest as error:
        then = ("resuming from its checkpoint, which rewrites it" if (folder / CHECKPOINT).is_file()
                else "it has no checkpoint, so it is trained again")
        log(f"{run.cell}: warning: {error}; {then}")
        return FolderState(Held.TO_TRAIN)
    budget_met = not run.budget_given or summary.get("planned_timesteps") == run.budget
    if summary["status"] == RunStatus.FINISHED and budget_met:
        return FolderState(Held.FINISHED)
    if summary["status"] == RunStatus.DIVERGED:
        reason = summary.get("reason") if isinstance(summary.get("reason"), str) else "the run diverged"
        return FolderState(Held.FAILED, f"{reason} (delete {folder} to train it again)")
    return FolderState(Held.TO_TRAIN)


# A grid's run folder belongs to one model and one set of settings: before anything trains, a folder that
# holds a run trained with other settings than the grid asks for now is refused. Without this check,
# ``compare --set learning_rate=0.001`` and then the same command without ``--set`` in the same ``--out``
# would take the first grid's finished runs as the second's (their folders have the same names), and
# tabulate runs of one learning rate under the settings of another.

# Fields that differ between the runs of one grid cell (how they ran differs too: learning_settings).
PER_RUN = ("seed", "total_timesteps")


def check_held_settings(folder: Path, wanted: PPOConfig) -> None:
    """BadRequest when ``folder`` holds a run whose config.json differs from the resolved config ``wanted``
    in a setting that changes what it learns. A folder without a readable config.json is left to the grid
    (it trains it, or says why it cannot); a field that the run's node-rl version did not have yet is not
    compared."""
    path = Path(folder) / "config.json"
    if not path.is_file():
        return
    try:
        saved = read_json_object(path)
    except BadRequest:
        return
    asked = dataclasses.asdict(wanted)
    differing = [name for name, value in learning_settings(asked).items()
                 if name not in PER_RUN and name in saved and saved[name] != value]
    if differing:
        held = ", ".join(f"{name}={saved[name]!r}" for name in differing)
        now = ", ".join(f"{name}={asked[name]!r}" for name in differing)
        raise BadRequest(f"{folder} holds a run trained with {held}, but this grid asks for {now}: a grid's "
                         "folders are its models' and its settings'; give runs of other settings another --out "
                         "(or a variant, NAME@KEY=VALUE), or delete the folder to train it again")
