"""What a comparison reads from one finished run folder.

``summary.json`` and ``config.json`` are checked as they are read: a file that is not
JSON, not an object, or lacks a field the table needs (or holds one of the wrong type)
is a ``BadRequest`` naming the file and what is wrong, never a traceback. config.json gets
the checks ``python -m node_rl.evaluate`` gives it (``PPOConfig.from_saved``), so that compare
never tabulates a run that evaluate refuses. The learning curves (the episode record's chunks and
the events after them) are read here too, once, and kept in the record: a run whose curves cannot
be read is refused with the rest, before the table or a plot is written.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from ..ppo import provenance
from ..ppo.checkpoint import is_json_int, is_json_number
from ..ppo.config import PPOConfig
from ..ppo.run_files import CHECKPOINT_LIMIT, FileMissing, opened, read_json_object
from ..ppo.envs import check_import_allowed
from ..ppo.outcomes import BadRequest, RunStatus
from .curve_chunks import run_series
from .settings import learning_settings
from .variants import model_of_run

EVALUATION_EPISODES = 10
RETURNS, LENGTHS, NFE = "charts/episodic_return", "charts/episodic_length", "ode/nfe"
NO_SERIES = (np.zeros(0), np.zeros(0))  # an MLP run logs no NFE


KINDS = {"a string": lambda v: isinstance(v, str), "an integer": is_json_int, "a number": is_json_number,
         "a number or null": lambda v: v is None or is_json_number(v),  # null: no episode had finished
         "an integer or null": lambda v: v is None or is_json_int(v)}
# The summary.json fields a comparison reads, and what each must hold.
SUMMARY_FIELDS = {"status": "a string", "env_id": "a string", "seed": "an integer", "total_timesteps": "an integer",
                  "final_return": "a number or null", "final_ep_len": "a number or null", "elapsed_s": "a number"}
OPTIONAL_SUMMARY_FIELDS = {"planned_timesteps": "an integer or null"}


def _shown(value) -> str:
    """A value as its JSON text, cut short."""
    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."


@dataclass(frozen=True)
class RunRecord:
    path: Path
    env_id: str
    model: str
    seed: int
    steps: int
    final_return: float  # mean of the last 100 training episodes (summary.json)
    final_ep_len: float
    elapsed_s: float
    eval_return: float  # deterministic, 10 episodes, with the run's saved normalization
    max_episode_steps: Optional[int] = None  # config.json's episode limit (None: the environment's own)
    mean_nfe: float = float("nan")  # field evaluations per forward pass, averaged over training (node only)
    # provenance.json's segments, oldest first; None for a run trained before node-rl recorded them
    segments: Optional[list] = field(default=None, compare=False)
    settings: dict = field(default_factory=dict, compare=False)  # config.json, for telling duplicates apart
    # tag -> (steps, values) of the curves the plots draw, read with the run; empty for a record made by hand
    series: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def name(self) -> str:
        return f"{self.env_id} {self.model} seed {self.seed}"


def read_summary(folder: Path) -> dict:
    """A run's summary.json, checked to hold every field a comparison reads, each of the right type."""
    path = Path(folder) / "summary.json"
    summary = read_json_object(path)
    missing = [name for name in SUMMARY_FIELDS if name not in summary]
    if missing:
        raise BadRequest(f"{path} lacks {', '.join(map(repr, missing))}")
    expected = {**SUMMARY_FIELDS, **{k: v for k, v in OPTIONAL_SUMMARY_FIELDS.items() if k in summary}}
    wrong = [f"{name!r} should be {kind}, not {_shown(summary[name])}" for name, kind in expected.items()
             if not KINDS[kind](summary[name])]
    if wrong:
        raise BadRequest(f"{path}: {'; '.join(wrong)}")
    return summary


def checkpoint_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    try:
        with opened(path, CHECKPOINT_LIMIT) as stream:
            for block in iter(lambda: stream.read(1 << 20), b""):
                digest.update(block)
    except FileMissing:
        raise BadRequest(f"{path} is missing: the run has no policy to evaluate (--no-eval skips evaluation)") from None
    except OSError as error:
        raise BadRequest(f"cannot read {path}: {error.strerror or error}") from None
    return digest.hexdigest()


def _evaluation(folder: Path, steps: int) -> dict:
    """Deterministic evaluation of the run's policy, cached in the folder (evaluation.json).

    The cache is keyed to the checkpoint it evaluated (its sha256) and the run's step count:
    a run extended or retrained since is evaluated again, and the cache rewritten."""
    from ..ppo.checkpoint import CHECKPOINT, write_json
    cache = folder / "evaluation.json"
    sha256 = checkpoint_sha256(folder / CHECKPOINT)
    try:
        cached = read_json_object(cache)
    except BadRequest:  # none yet, or unreadable: evaluate again
        cached = {}
    if (cached.get("checkpoint_sha256") == sha256 and cached.get("steps") == steps
            and is_json_number(cached.get("mean_return"))):
        return cached
    from ..evaluate import evaluate  # torch and gymnasium: only when the cache does not hold the evaluation
    try:
        # compare says in one line which runs came from elsewhere (machines.py), not once a run here
        result = evaluate(str(folder), episodes=EVALUATION_EPISODES, deterministic=True, warn_if_elsewhere=False)
    except BadRequest:
        raise
    except (ValueError, KeyError, RuntimeError) as error:  # e.g. a checkpoint that does not fit its config.json
        text = " ".join(str(error).split())  # load_state_dict lists every mismatch, a line each
        raise BadRequest(f"cannot evaluate {folder}: {type(error).__name__}: "
                         f"{text if len(text) <= 200 else text[:197] + '...'}") from None
    result = {**result, "checkpoint_sha256": sha256, "steps": steps, "machine": provenance.this_machine()}
    try:
        write_json(cache, result)
    except OSError:  # a read-only folder: the evaluation is still used, only not cached
        pass
    return result


def _config(folder: Path) -> dict:
    """A run's config.json, checked as evaluate checks it (every field there, each of its type), and to name a
    model and hold a valid episode limit."""
    path = folder / "config.json"
    config = read_json_object(path)
    PPOConfig.from_saved(config, str(path))  # evaluate's checks; the table keeps the file's dict, as read
    limit = config.get("max_episode_steps")
    if limit is not None and not (is_json_int(limit) and limit > 0):
        raise BadRequest(f"{path}: 'max_episode_steps' should be a positive integer or null, not {_shown(limit)}")
    policy = config.get("policy")
    if policy not in ("mlp", "node"):
        raise BadRequest(f"{path}: 'policy' should be \"mlp\" or \"node\", not {_shown(policy)}")
    if policy == "node" and not isinstance(config.get("solver"), str):
        raise BadRequest(f"{path}: 'solver' should be a solver name, not {_shown(config.get('solver'))}")
    return config


def curves_of(folder: Path, policy: str) -> dict:
    """The series the table and the plots read, each kind's chunks once; BadRequest for a chunk or an event
    file that cannot be read (the message names it)."""
    try:
        series = run_series(folder, (RETURNS, LENGTHS, NFE) if policy == "node" else (RETURNS, LENGTHS))
    except OSError as error:
        raise BadRequest(f"cannot read the learning curves of {folder}: {error.strerror or error}") from None
    return {NFE: NO_SERIES, **series}


def mean_nfe(folder: Path) -> float:
    """The mean over training of the ``ode/nfe`` the trainer logs each update (field evaluations per forward
    pass); nan when the run logged none."""
    return _mean(run_series(folder, (NFE,))[NFE][1])


def _mean(values: np.ndarray) -> float:
    return float(values.mean()) if len(values) else float("nan")


def read_run(folder: Path, evaluate: bool = True) -> RunRecord:
    """The table's record of a finished run, with its curves; BadRequest, naming the file and the problem, for a
    folder that cannot be read (or whose policy cannot be evaluated)."""
    folder = Path(folder)
    summary = read_summary(folder)
    config = _config(folder)
    if config.get("env_id") != summary["env_id"]:
        raise BadRequest(f"{folder}: summary.json's env_id {_shown(summary['env_id'])} is not config.json's "
                         f"{_shown(config.get('env_id'))}: the two files come from different runs")
    # The table's aggregates make the environment: a module:EnvId imports only with the user's say-so.
    check_import_allowed(summary["env_id"], folder / "config.json")
    model = model_of_run(config, str(folder / "config.json"))
    if summary["status"] != RunStatus.FINISHED:
        raise BadRequest(f"{folder} has not finished (status {summary['status']!r}); resume it first")
    steps = summary["total_timesteps"]
    series = curves_of(folder, config["policy"])  # before evaluating: a run refused here costs no episodes
    eval_return = _evaluation(folder, steps)["mean_return"] if evaluate else float("nan")
    return RunRecord(path=folder, env_id=summary["env_id"], model=model, seed=summary["seed"], steps=steps,
                     final_return=_number(summary["final_return"]), final_ep_len=_number(summary["final_ep_len"]),
                     elapsed_s=float(summary["elapsed_s"]), eval_return=eval_return,
                     max_episode_steps=config.get("max_episode_steps"), mean_nfe=_mean(series[NFE][1]),
                     segments=provenance.read(folder), settings=config, series=series)


def _number(value) -> float:
    return float("nan") if value is None else float(value)  # summary.json writes "no episode yet" as null


def find_runs(roots) -> list[Path]:
    """Every run folder (one holding a summary.json) under the given folders, readable or not."""
    found = []
    for root in roots:
        root = Path(root)
        if not root.exists():
            raise BadRequest(f"no such folder: {root}")
        if (root / "summary.json").exists():
            found.append(root)
        else:
            found.extend(sorted(p.parent for p in root.rglob("summary.json")))
    found = list(dict.fromkeys(path.resolve() for path in found))  # overlapping roots: each run once
    if not found:
        raise BadRequest(f"no run folders (with a summary.json) under {', '.join(map(str, roots))}")
    return found


# Two folders holding the same run must count once: ``compare --runs`` over a grid and a copy of it
# would otherwise take two copies of one run for two seeds, and narrow every interval.
#
# Runs are the same when they share environment, model, seed and budget and were trained with the same
# settings (config.json, less where the run lives and how it ran: folder, threads, progress bar...).
# Such copies are counted once, with a warning naming both folders. Two runs that share environment,
# model, seed and budget but not their settings are refused: a row would pool different experiments
# under one model name.
def without_duplicates(records: list[RunRecord], warn) -> list[RunRecord]:
    """``records`` with each run once (the first folder found); ``warn`` gets a line per copy dropped.
    BadRequest for two runs of one environment, model, seed and budget with different settings."""
    kept: dict = {}
    result = []
    for record in records:
        key = (record.env_id, record.model, record.seed, record.steps)
        first = kept.get(key)
        if first is None:
            kept[key] = record
            result.append(record)
            continue
        ours, theirs = learning_settings(first.settings), learning_settings(record.settings)
        if ours != theirs:
            differing = sorted(name for name in ours.keys() | theirs.keys() if ours.get(name) != theirs.get(name))
            shown = ", ".join(f"{name} {ours.get(name)!r} / {theirs.get(name)!r}" for name in differing)
            raise BadRequest(f"{first.path} and {record.path} are both {record.name} at {record.steps:,} steps, but "
                             f"trained with other settings ({shown}): a row would pool two experiments; tabulate "
                             "them apart (--runs with one of them)")
        warn(f"{record.path} is a copy of the run in {first.path} ({record.name}, the same settings): "
             "counted once, from the first")
    return result
