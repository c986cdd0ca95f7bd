"""One run of a grid, as a worker process trains it: here, in a ``--jobs`` child, or as a Ray task.

``train_run`` looks at the run folder when it starts, not when the run was planned: a retry after a
worker died finds the checkpoint that the dead worker wrote and resumes from it. A failure of the
run's own (a ``BadRequest``, a diverged run) comes back as an outcome, not an exception, so that the
driver reports it and never retries it; only a worker that dies without an outcome is retried.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import time
import uuid
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Optional

import torch

from ..ppo import BadRequest, PPOConfig, TrainingStopped, resumed_config, train
from ..ppo.checkpoint import CHECKPOINT, is_json_int, load_checkpoint, write_json
from ..ppo.run_folder import FolderInUse
from ..ppo.outcomes import RunStatus

WORKER_FILE = "worker.json"  # who trains the run now: task, attempt, host and pid (the driver's "started" event)
# A worker that died on a node that left keeps the folder's lock until its filesystem lease ends
# (NFS: about 90 s); a retry waits that long for it rather than failing the run.
LOCK_WAIT_S = 180.0


@dataclass(frozen=True)
class RunTask:
    """What a worker needs to train one run: the config of a new run, and what a resume may change."""
    config: PPOConfig  # a new run's config; a resume takes the folder's own, with the grid's overrides
    attempt: int = 1  # 1, then 2, 3... for each retry after a worker died
    budget_given: bool = False  # --total-timesteps was given: a resume trains to it (else to its own budget)
    # The grid's settings beyond env, model and seed (--torch-threads...): a resume takes those it may change,
    # and refuses the others where they differ from the run's own (resumed_config).
    overrides: dict = dataclasses.field(default_factory=dict)
    # Tells this task's worker.json from one that an earlier driver's task left in the folder.
    task_id: str = dataclasses.field(default_factory=lambda: uuid.uuid4().hex)

    @property
    def folder(self) -> Path:
        return Path(self.config.run_dir)

    def resume_overrides(self) -> dict:
        # The grid's own env id, given on its command line: a module:EnvId there may be imported on resuming.
        # --compile is left out: a run resumes as it started, compiled or eager, so that its kernels never mix.
        kept = {name: value for name, value in self.overrides.items() if name != "compile"}
        overrides = {**kept, "progress": self.config.progress, "env_id": self.config.env_id}
        return {**overrides, "total_timesteps": self.config.total_timesteps} if self.budget_given else overrides


class Ended(str, Enum):
    """How an attempt at a run ended (a str, so that it prints as its word)."""
    FINISHED = "finished"
    FAILED = "failed"  # for its own reason (a BadRequest, a diverged run): reported, never retried
    INTERRUPTED = "interrupted"  # a stop request: it kept its last checkpoint, and the same command resumes it

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class RunOutcome:
    status: Ended
    reason: Optional[str] = None  # why it failed
    final_return: Optional[float] = None
    resumed: bool = False  # this attempt continued from a checkpoint


def train_run(task: RunTask) -> RunOutcome:
    """Trains (or resumes) the task's run to its budget; returns how it ended. A worker killed meanwhile
    returns nothing: that is the driver's sign to retry."""
    # Before the first torch operation (checking the config builds the networks): a forked worker must not
    # enter an OpenMP region with a thread count it inherited (see pools.start_method).
    torch.set_num_threads(task.config.torch_threads)
    resumed = (task.folder / CHECKPOINT).is_file()
    try:
        _announce(task, resumed)
        deadline = time.monotonic() + LOCK_WAIT_S
        while True:
            resumed = (task.folder / CHECKPOINT).is_file()  # again: the lock's holder may have written one
            try:
                summary = train(resumed_config(str(task.folder), task.resume_overrides()) if resumed
                                else task.config)
                break
            except FolderInUse:
                if time.monotonic() > deadline:
                    raise
                time.sleep(1.0)
    except (BadRequest, TrainingStopped) as error:
        return RunOutcome(Ended.FAILED, " ".join(str(error).split()), resumed=resumed)
    except KeyboardInterrupt:  # a second Ctrl-C, or a cancelled Ray task: the last checkpoint stays
        return RunOutcome(Ended.INTERRUPTED, resumed=resumed)
    if summary["status"] != RunStatus.FINISHED:
        return RunOutcome(Ended.INTERRUPTED, resumed=resumed)
    return RunOutcome(Ended.FINISHED, final_return=summary["final_return"], resumed=resumed)


def checkpoint_step(folder: Path) -> Optional[int]:
    """The step a resume of the run continues from: its checkpoint's own (summary.json can be one checkpoint
    behind, after a kill between the two writes); None when there is no readable checkpoint."""
    try:
        step = load_checkpoint(folder / CHECKPOINT).get("global_step")
    except BadRequest:  # training refuses it in its own words
        return None
    return step if is_json_int(step) else None


def _announce(task: RunTask, resumed: bool) -> None:
    """worker.json: the driver's "started" (or "resumed from step N") event for this attempt, whenever it
    looks: summary.json's step moves on once training does."""
    steps = checkpoint_step(task.folder) if resumed else None
    try:
        task.folder.mkdir(parents=True, exist_ok=True)
        write_json(task.folder / WORKER_FILE, {"task_id": task.task_id, "attempt": task.attempt,
                                               "host": socket.gethostname(),
                                               "pid": os.getpid(), "resumed": resumed,
                                               "resumed_from_step": steps,
                                               "started": time.time()})
    except OSError as error:
        raise BadRequest(f"cannot write the run folder {task.folder}: {error.strerror or error}") from None

