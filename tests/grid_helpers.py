"""Shared by the parallel and Ray grid tests: the one grid they all train, its results, and a driver
process to start, watch and kill."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

MODELS, SEEDS = ("ppo", "node-rk4"), (1, 2)
STEPS = 16384  # 16 updates of the classic preset's 1024 steps, a checkpoint every 2: a run of a few seconds
GRID_ARGS = ["--env-id", "Acrobot-v1", "--models", *MODELS, "--seeds", *map(str, SEEDS), "--total-timesteps",
             str(STEPS), "--checkpoint-every", "2", "--no-eval", "--no-progress"]
DRIVER_TIMEOUT_S = 300


def run_folder(out, model: str, seed: int) -> Path:
    return Path(out) / "Acrobot-v1" / model / f"seed-{seed}"


def summary(out, model: str, seed: int) -> dict:
    return json.loads((run_folder(out, model, seed) / "summary.json").read_text())


def final_returns(out) -> dict:
    """(model, seed) -> final_return of every run of the grid, each checked to have finished its budget."""
    returns = {}
    for model in MODELS:
        for seed in SEEDS:
            record = summary(out, model, seed)
            assert record["status"] == "finished" and record["total_timesteps"] == STEPS, (model, seed, record)
            returns[model, seed] = record["final_return"]
    return returns


def start_driver(args, log: Path, env=None) -> subprocess.Popen:
    """``python -m node_rl.compare ARGS`` in a session of its own (a kill -9 of it reaches no one else)."""
    stream = open(log, "w")
    return subprocess.Popen([sys.executable, "-m", "node_rl.compare", *map(str, args)], stdout=stream,
                            stderr=subprocess.STDOUT, start_new_session=True, env={**os.environ, **(env or {})})


def wait_for(condition, timeout_s: float, what: str, poll_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def worker_after_first_checkpoint(folder: Path, attempt: int = 1):
    """The pid of the worker that trains ``folder`` once its first checkpoint is written, else None."""
    try:
        worker = json.loads((folder / "worker.json").read_text())
    except (OSError, ValueError):
        return None
    if worker["attempt"] != attempt or not (folder / "checkpoint.pt").is_file():
        return None
    return worker["pid"]


def kill9(pid: int) -> None:
    os.kill(pid, signal.SIGKILL)


def finish(driver: subprocess.Popen, log: Path) -> str:
    """Waits for the driver and returns its output; kills its whole session if it outlives the timeout."""
    try:
        driver.wait(timeout=DRIVER_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(driver.pid, signal.SIGKILL)
        raise AssertionError(f"the driver ran past {DRIVER_TIMEOUT_S} s:\n{log.read_text()}") from None
    return log.read_text()
