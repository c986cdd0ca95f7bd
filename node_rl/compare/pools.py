"""Where a grid's runs train, on this machine: ``InlinePool`` (one after another in this process, as
``--jobs 1``) and ``ProcessPool`` (``--jobs N``: up to N at once, a process each). ``ray_pool.RayPool``
is the same interface on a Ray cluster.

A pool takes tasks (``submit``) and gives back, for each run that ended, its ``RunOutcome`` or a
``WorkerDied`` when the process training it ended without one (kill -9, the OOM killer, a lost node);
the scheduler retries the latter. ``stop`` asks every running run to checkpoint and stop.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass

from .worker import RunOutcome, RunTask, train_run

THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


@dataclass(frozen=True)
class WorkerDied:
    reason: str  # e.g. "its worker process was killed by SIGKILL"


def exit_reason(exitcode) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"its worker process was killed by {name}"
    return f"its worker process exited with status {exitcode} without a result"


class InlinePool:
    """Trains each run in this process when asked for results, with its own progress bar: ``--jobs 1``."""
    slots = 1
    starts_at_submit = True

    def __init__(self):
        self._queued: list = []

    def submit(self, run, task: RunTask) -> None:
        self._queued.append((run, task))

    def completed(self, timeout: float) -> list:
        done, self._queued = [(run, train_run(task)) for run, task in self._queued], []
        return done

    def stop(self) -> None:  # the run in this process has its own Ctrl-C handling, and nothing else runs
        pass

    def close(self) -> None:
        pass


def _watch_parent() -> None:
    """A worker whose driver died (kill -9) would train on unseen and hold the folder's lock against the
    driver's rerun: it stops itself, as on SIGTERM (a checkpoint after this update)."""
    parent = os.getppid()
    while os.getppid() == parent:
        time.sleep(1.0)
    while True:  # the first stops the run; one more ends the worker, idle between runs, whose pipe never closes
        os.kill(os.getpid(), signal.SIGTERM)  # (a forked worker holds copies of the driver's pipe ends)
        time.sleep(1.0)


def _worker(connection) -> None:
    """A worker process: trains the tasks it is sent, one at a time, until it is sent None."""
    threading.Thread(target=_watch_parent, daemon=True).start()
    while True:
        # Between runs a Ctrl-C or SIGTERM has nothing to save; during one, the run's own handlers take them.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        try:
            task = connection.recv()
            if task is None:
                return
            outcome = train_run(task)
            connection.send(outcome)
        except (EOFError, OSError):  # the driver is gone: the run has stopped with its checkpoint
            return


def start_method(torch_threads: int) -> str:
    """fork on Linux for one-thread runs: a worker starts at once, with torch and the trainer already
    imported, where a fresh interpreter (spawn) spends two or three seconds on imports. A forked child
    hangs in its first multi-threaded torch operation when the parent had started OpenMP's thread pool
    (measured here: a child that sets 2 threads hangs, one that sets 1 does not); ``train_run`` sets the
    run's thread count before any torch operation, so one thread is safe whatever the driver did.
    Otherwise, and off Linux, spawn."""
    return "fork" if sys.platform.startswith("linux") and torch_threads == 1 else "spawn"


# Each worker trains one run after another. Written here rather than with concurrent.futures'
# ProcessPoolExecutor: that marks the whole pool broken when one worker dies, and a dead worker here
# must cost only its own run (retried), not the others running beside it.
class ProcessPool:
    """Up to ``jobs`` runs at once, each in a worker process of its own: ``--jobs N``."""
    starts_at_submit = False  # the worker's worker.json says when, with its pid

    def __init__(self, jobs: int, torch_threads: int = 1):
        self.slots = jobs
        self._context = multiprocessing.get_context(start_method(torch_threads))
        # The BLAS and OpenMP pools of each worker as small as its torch: N workers on N cores, not N x N threads
        # (read when a spawned worker loads the libraries; a forked one has torch's set by train_run).
        self._environment = {name: str(torch_threads) for name in THREAD_VARIABLES}
        self._idle: list = []  # (process, connection)
        self._busy: dict = {}  # run -> (process, connection)

    def _new_worker(self):
        receive, send = self._context.Pipe(duplex=True)
        saved = {name: os.environ.get(name) for name in self._environment}
        os.environ.update({name: value for name, value in self._environment.items() if saved[name] is None})
        try:
            process = self._context.Process(target=_worker, args=(send,), name="node-rl grid worker", daemon=False)
            process.start()
        finally:
            for name, value in saved.items():
                if value is None:
                    os.environ.pop(name, None)
        send.close()
        return process, receive

    def submit(self, run, task: RunTask) -> None:
        task = dataclasses.replace(task, config=dataclasses.replace(task.config, progress=False))  # no bars
        worker = self._idle.pop() if self._idle else self._new_worker()
        worker[1].send(task)
        self._busy[run] = worker

    def completed(self, timeout: float) -> list:
        waiting = {}
        for run, (process, connection) in self._busy.items():
            waiting[connection] = waiting[process.sentinel] = run
        ready = multiprocessing.connection.wait(list(waiting), timeout)
        done = []
        for run in dict.fromkeys(waiting[item] for item in ready):
            process, connection = self._busy.pop(run)
            outcome = None
            try:
                if connection.poll():
                    outcome = connection.recv()
            except (EOFError, OSError):
                outcome = None
            if isinstance(outcome, RunOutcome):
                self._idle.append((process, connection))
            else:
                connection.close()
                process.join()
                outcome = WorkerDied(exit_reason(process.exitcode))
            done.append((run, outcome))
        return done

    def stop(self) -> None:
        for process, _ in self._busy.values():
            if process.pid is not None and process.is_alive():
                os.kill(process.pid, signal.SIGTERM)  # each saves a checkpoint after its current update

    def close(self) -> None:
        for _, connection in self._idle:
            try:
                connection.send(None)
            except OSError:
                pass
        for process, connection in [*self._idle, *self._busy.values()]:
            process.join(timeout=10)
            if process.is_alive():
                process.terminate()
                process.join(timeout=10)
            connection.close()
        self._idle, self._busy = [], {}
