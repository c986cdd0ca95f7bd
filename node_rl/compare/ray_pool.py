"""``--ray ADDRESS``: the grid's runs as Ray tasks, one per run, on a running cluster or one started here.

Every run is submitted at once, so that Ray (and its autoscaler) sees the whole demand; each task asks
for ``--cpus-per-run`` CPUs and ``--gpus-per-run`` GPUs. Ray's own task retries are off
(``max_retries=0``): the driver retries a run whose worker or node died itself, so that it can say
so, and so that a retry resumes from the run's checkpoint in the shared ``--out`` folder. A run that
raised is a failure of its own, never retried.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import logging
import re
import socket
import threading

from ..ppo.outcomes import BadRequest
from .pools import WorkerDied
from .worker import Ended, RunOutcome, RunTask, train_run

ADDRESS_FORMS = "'auto' (the cluster this machine belongs to), 'local' (start one here) or HOST:PORT of a head node"
EXTRA = "pip install 'node-rl[ray]'"


def check_ray_address(address: str) -> None:
    if address in ("auto", "local"):
        return
    match = re.fullmatch(r"(\[[0-9A-Fa-f:]+\]|[A-Za-z0-9.\-]+):(\d+)", address)
    if match is None or not 0 < int(match.group(2)) < 65536:
        raise BadRequest(f"--ray {address!r}: the address is {ADDRESS_FORMS}")


def check_head_reachable(address: str, timeout_s: float = 5.0) -> None:
    """A HOST:PORT with nothing listening is refused at once: Ray itself retries its connection for minutes."""
    host, port = address.rsplit(":", 1)
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except OSError as error:
        raise BadRequest(f"--ray {address}: cannot connect to a Ray cluster ({error.strerror or error}); start "
                         "one with `ray start --head`, or use --ray local") from None


def check_ray_installed() -> None:
    if importlib.util.find_spec("ray") is None:
        raise BadRequest(f"--ray needs Ray, which is not installed: {EXTRA}")


def _reason(error: BaseException) -> str:
    text = " ".join(str(error).split())
    return text if len(text) <= 300 else text[:297] + "..."


class RayPool:
    slots = None  # Ray queues what it cannot place yet
    starts_at_submit = False  # a task starts when Ray places it: worker.json says when

    def __init__(self, address: str, cpus_per_run: float = 1.0, gpus_per_run: float = 0.0, log=print):
        check_ray_address(address)
        check_ray_installed()
        import ray
        self._ray = ray
        if address not in ("auto", "local"):
            check_head_reachable(address)
        try:
            if address == "local":
                ray.init(address="local", include_dashboard=False, logging_level=logging.WARNING)
            else:
                ray.init(address=address, logging_level=logging.WARNING)
        except (ConnectionError, ray.exceptions.RayError, ValueError, RuntimeError) as error:
            raise BadRequest(f"--ray {address}: cannot connect to a Ray cluster ({_reason(error)}); start one "
                             "with `ray start --head`, or use --ray local. Ray 2.61 and later need the cluster's "
                             "token here too (RAY_AUTH_TOKEN or `ray get-auth-token`)") from None
        self._task = ray.remote(train_run).options(num_cpus=cpus_per_run, num_gpus=gpus_per_run, max_retries=0)
        self._refs: dict = {}  # ObjectRef -> run
        resources = ray.cluster_resources()
        for name, wanted in (("CPU", cpus_per_run), ("GPU", gpus_per_run)):
            if wanted > resources.get(name, 0):
                log(f"warning: each run asks for {wanted:g} {name}s, and the cluster has {resources.get(name, 0):g} "
                    "now: runs wait until nodes that have them join")

    def submit(self, run, task: RunTask) -> None:
        task = dataclasses.replace(task, config=dataclasses.replace(task.config, progress=False))
        self._refs[self._task.remote(task)] = run

    def completed(self, timeout: float) -> list:
        ray = self._ray
        if not self._refs:
            return []
        ready, _ = ray.wait(list(self._refs), num_returns=1, timeout=timeout)
        if ready:
            ready, _ = ray.wait(list(self._refs), num_returns=len(self._refs), timeout=0)
        done = []
        for ref in ready:
            run = self._refs.pop(ref)
            try:
                result = ray.get(ref)
            except ray.exceptions.TaskCancelledError:
                result = RunOutcome(Ended.INTERRUPTED)
            except ray.exceptions.RayTaskError as error:  # the run raised: its own failure
                result = RunOutcome(Ended.FAILED, _reason(error.cause if error.cause is not None else error))
            except ray.exceptions.RayError as error:  # its worker or node died
                result = WorkerDied(f"its Ray worker died ({type(error).__name__}: {_reason(error)})")
            done.append((run, result))
        return done

    def stop(self) -> None:
        for ref in self._refs:
            self._ray.cancel(ref)  # a KeyboardInterrupt in the task: its last checkpoint stays

    def close(self) -> None:
        for ref in self._refs:
            self._ray.cancel(ref, force=True)
        self._refs.clear()
        # Ray's shutdown waits for each of its processes to exit in turn (a second or more for a local
        # instance). It runs beside the reading of the runs and the writing of the table and curves; the
        # interpreter waits for the thread before it exits.
        threading.Thread(target=self._ray.shutdown, name="ray shutdown").start()
