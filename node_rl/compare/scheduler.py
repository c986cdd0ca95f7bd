"""Training a comparison grid: the runs that ``plan.py`` planned and found missing, handed to a pool
(``pools.py``: here, ``--jobs`` processes, a Ray cluster) by the driver's loop, ``Scheduler``. It hands the
runs out as the pool has room, retries a run whose worker died (it resumes from its last checkpoint),
records the runs that failed for their own reason, and reports every event (``grid_progress.GridProgress``).

The first Ctrl-C or SIGTERM stops handing out runs and asks the running ones to checkpoint and stop;
the same command run again resumes them. A second Ctrl-C stops at once.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Optional

from ..ppo.checkpoint import is_json_int
from ..ppo.run_files import read_json_object
from ..ppo.outcomes import BadRequest
from ..ppo.interrupt import StopRequests
from ..ppo.outcomes import TrainingStopped
from .plan import GridResult, Held, folder_state, plan_grid
from .grid_progress import GridProgress
from .pools import InlinePool, WorkerDied
from .worker import WORKER_FILE, Ended, RunOutcome, checkpoint_step

POLL_S = 1.0  # how long the loop waits for a run to end before it looks at the running runs' files


def train_grid(env_ids, models, seeds, out: Path, total_timesteps: Optional[int] = None, progress: bool = True,
               overrides: Optional[dict] = None, log=print, make_pool=None, retries: int = 2) -> GridResult:
    """Trains every missing run of the grid in the pool that ``make_pool()`` gives (called once the grid
    is checked, so that a typo is refused before a cluster is joined; default: one run after another,
    here), retrying up to ``retries`` times a run whose worker died. A run that fails for its own reason
    is reported in the result and the rest go on. BadRequest, before anything trains, for a grid with a
    run that could not be trained."""
    runs = plan_grid(env_ids, models, seeds, out, total_timesteps, progress, overrides)
    return Scheduler(runs, InlinePool() if make_pool is None else make_pool(), retries, log).run()


def run_grid(*args, **kwargs) -> list[Path]:
    """``train_grid`` (the same arguments) for a caller that wants the run folders, in grid order:
    TrainingStopped, once the rest of the grid is done, when a run failed or a stop request ended the grid."""
    result = train_grid(*args, **kwargs)
    if result.failed:
        raise TrainingStopped("; ".join(f"{run.cell} failed: {reason}" for run, reason in result.failed.items()))
    if result.interrupted:
        raise TrainingStopped("the grid was stopped before every run finished; run it again to resume")
    return [run.folder for run in result.finished]


class Scheduler:
    def __init__(self, runs, pool, retries: int, log):
        self.runs, self.pool, self.retries, self.log = list(runs), pool, retries, log
        self.progress = GridProgress(self.runs, pool.slots, _LogStream(log))
        self.outcomes: dict = {}  # run -> RunOutcome, for the runs that ended
        self.running: dict = {}  # run -> its attempt
        self.task_ids: dict = {}  # run -> the id of the task it was last submitted as
        self.announced: set = set()  # running runs whose start was reported

    def run(self) -> GridResult:
        pending = deque()
        for run in self.runs:
            held, reason = folder_state(run, self.log)
            if held is Held.TO_TRAIN:
                pending.append((run, 1))
                continue
            self.outcomes[run] = RunOutcome(Ended(held.value), reason)
            self.progress.already_done(run, reason)
        if pending:
            self.progress.overall()
        stopping = False
        try:
            with StopRequests() as stop:
                while self.running or (pending and not stopping):
                    while pending and not stopping and (self.pool.slots is None or len(self.running) < self.pool.slots):
                        self._submit(*pending.popleft())
                    for run, result in self.pool.completed(POLL_S):
                        self._ended(run, result, pending, stopping)
                    self._announce_starts()
                    self.progress.poll()
                    interrupted = any(outcome.status is Ended.INTERRUPTED for outcome in self.outcomes.values())
                    if (stop.requested or interrupted) and not stopping:
                        stopping = True
                        self.pool.stop()
        finally:
            self.pool.close()
        finished = [run for run in self.runs if run in self.outcomes and self.outcomes[run].status is Ended.FINISHED]
        failed = {run: o.reason for run, o in self.outcomes.items() if o.status is Ended.FAILED}
        return GridResult(finished, failed, interrupted=stopping)

    def _submit(self, run, attempt: int) -> None:
        self.running[run] = attempt
        if self.pool.starts_at_submit:
            self.announced.add(run)
            step = checkpoint_step(run.folder)
            self.progress.started(run, step is not None, from_step=step)
        task = run.task(attempt)
        self.task_ids[run] = task.task_id
        self.pool.submit(run, task)

    def _announce_starts(self) -> None:
        """A cluster queues tasks: a run has started when its worker wrote worker.json for this task."""
        for run in self.running:
            if run in self.announced:
                continue
            try:
                worker = read_json_object(run.folder / WORKER_FILE)
            except BadRequest:
                continue
            if worker.get("task_id") == self.task_ids[run]:
                self.announced.add(run)
                self.progress.started(run, worker.get("resumed") is True,
                                      f" on {worker.get('host')} (pid {worker.get('pid')})",
                                      step if is_json_int(step := worker.get("resumed_from_step")) else None)

    def _ended(self, run, result, pending: deque, stopping: bool) -> None:
        attempt = self.running.pop(run)
        self.announced.discard(run)
        if isinstance(result, WorkerDied):
            if stopping:  # killed while stopping (before it could checkpoint): the rerun resumes it
                result = RunOutcome(Ended.INTERRUPTED)
            elif attempt <= self.retries:
                self.progress.retried(run, attempt, self.retries, result.reason)
                pending.appendleft((run, attempt + 1))
                return
            else:
                result = RunOutcome(Ended.FAILED, f"{result.reason} ({attempt} times: --retries {self.retries} "
                                              "used up)")
        self.outcomes[run] = result
        self.progress.ended(run, result)


class _LogStream:
    """A stream whose lines go to ``log`` (the caller's print or list.append)."""

    def __init__(self, log):
        self.log = log

    def write(self, text: str) -> None:
        for line in text.splitlines():
            self.log(line)

    def flush(self) -> None:
        pass
