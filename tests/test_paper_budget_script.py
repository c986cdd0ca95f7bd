"""docs/results/paper_budget.sh start, status and stop, for real, in a made-up checkout whose pinned worktree's
python is a stand-in for compare: start runs two lanes in the background and records their pids; stop reaches
each lane's driver (a background job starts with SIGINT ignored, so stop sends SIGTERM), waits for both lanes
and leaves each run stopped, so that the next start takes the same runs up again."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
# compare's stand-in, as the worktree venv's python: a long run that checkpoints and exits 130 on SIGTERM, as a
# compare driver does, and logs what it was asked to train and when it was stopped
STAND_IN = """#!/usr/bin/env python3
import json, signal, sys, time
from pathlib import Path
args = sys.argv[1:]
run = {flag: args[args.index(flag) + 1] for flag in ("--env-id", "--models", "--seeds", "--out")}
folder = Path(run["--out"]) / run["--env-id"] / run["--models"] / f"seed-{run['--seeds']}"
folder.mkdir(parents=True, exist_ok=True)
name = f"{run['--env-id']} {run['--models']} {run['--seeds']}"
log = Path(run["--out"]) / "stand_in.log"

def stopped(signum, frame):
    (folder / "summary.json").write_text(json.dumps({"status": "interrupted"}))
    with open(log, "a") as stream:
        stream.write(f"stopped {name} by {signal.Signals(signum).name}\\n")
    sys.exit(130)

signal.signal(signal.SIGTERM, stopped)
with open(log, "a") as stream:
    stream.write(f"started {name}\\n")
(folder / "summary.json").write_text(json.dumps({"status": "running"}))
time.sleep(120)
"""


def _sh(repo: Path, *args: str, path: str = os.environ["PATH"]) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "docs/results/paper_budget.sh", *args], cwd=repo, capture_output=True, text=True,
                          timeout=60, env={**os.environ, "PAPER_BUDGET_WORKTREE": str(repo), "PATH": path,
                                           # a narrow terminal: ps cuts its lines at $COLUMNS unless told not to, and
                                           # the made-up checkout's lane path is longer than this (the clean-clone CI
                                           # at f0bcf69 failed here: a second start was not refused)
                                           "COLUMNS": "40"})


@pytest.fixture
def repo(tmp_path):
    """A checkout at a pinned commit that is its own worktree, with the grid's two scripts and a venv whose
    python is the stand-in."""
    repo = tmp_path / "checkout"
    (repo / "docs" / "results").mkdir(parents=True)
    for script in ("paper_budget.sh", "paper_budget_lane.sh"):
        shutil.copy(RESULTS / script, repo / "docs" / "results" / script)
    shutil.copy(RESULTS.parents[1] / ".gitignore", repo / ".gitignore")  # what snapshot must not stage
    git = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    subprocess.run([*git, "add", "."], check=True)
    subprocess.run([*git, "commit", "-qm", "pinned"], check=True)
    pin = subprocess.run([*git, "rev-parse", "HEAD"], check=True, capture_output=True, text=True).stdout
    (repo / "results" / "paper-budget").mkdir(parents=True)
    (repo / "results" / "paper-budget" / "pinned-commit").write_text(pin)
    python = repo / ".venv" / "bin" / "python"
    python.parent.mkdir(parents=True)
    python.write_text(STAND_IN)
    python.chmod(0o755)
    yield repo
    _sh(repo, "stop")  # whatever a failing test left running


def _log_lines(repo: Path, count: int) -> list[str]:
    log = repo / "results" / "paper-budget" / "stand_in.log"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        lines = log.read_text().splitlines() if log.exists() else []
        if len(lines) >= count:
            return lines
        time.sleep(0.1)
    raise AssertionError(f"the stand-in logged {lines}, not {count} lines")


def _lanes_alive(repo: Path) -> bool:
    return subprocess.run(["pgrep", "-f", f"paper_budget_lane.sh {repo}"], capture_output=True).returncode == 0


def test_start_runs_two_lanes_and_stop_checkpoints_both_runs(repo):
    started = _sh(repo, "start")
    assert started.returncode == 0 and "training 12 runs in 2 lanes" in started.stdout
    first = sorted(_log_lines(repo, 2))
    assert first == ["started Humanoid-v5 node-rk4 1", "started Humanoid-v5 ppo 1"]  # the order's first two runs
    pids = (repo / "results" / "paper-budget" / "grid.pid").read_text().split()
    assert len(pids) == 2
    again = _sh(repo, "start")
    assert again.returncode == 1 and "the grid is running" in again.stdout

    began = time.monotonic()
    assert _sh(repo, "stop").returncode == 0
    assert time.monotonic() - began < 30
    assert sorted(_log_lines(repo, 4)[2:]) == ["stopped Humanoid-v5 node-rk4 1 by SIGTERM",
                                               "stopped Humanoid-v5 ppo 1 by SIGTERM"]
    assert not _lanes_alive(repo) and not (repo / "results" / "paper-budget" / "grid.pid").exists()
    for model in ("ppo", "node-rk4"):
        summary = repo / "results" / "paper-budget" / "Humanoid-v5" / model / "seed-1" / "summary.json"
        assert json.loads(summary.read_text())["status"] == "interrupted"

    assert _sh(repo, "start").returncode == 0  # the same runs again, not the next ones
    assert sorted(_log_lines(repo, 6)[4:]) == ["started Humanoid-v5 node-rk4 1", "started Humanoid-v5 ppo 1"]
    assert _sh(repo, "stop").returncode == 0 and not _lanes_alive(repo)


def test_stop_says_so_when_nothing_is_running(repo):
    stopped = _sh(repo, "stop")
    assert stopped.returncode == 1 and "the grid is not running" in stopped.stdout


def test_progress_gives_each_runs_steps_and_its_records_last_100_episodes(repo):
    """The figures of docs/results.md's status line: episode k of this record ends at step 1,000 k with return k and
    length 2 k, so its last 100 of 200 average 150.5 and 301.0."""
    record = repo / "results" / "paper-budget" / "HalfCheetah-v5" / "node-rk4" / "seed-2" / "record"
    record.mkdir(parents=True)
    rows = [f"{1_000 * k},{float(k)!r},{2 * k}" for k in range(1, 201)]
    (record / "episodes-1000-200000.csv").write_text("\n".join(["step,return,length", *rows]) + "\n")
    # its second segment ran on a CPU with other kernels (the record's own words for it)
    machine = {"cpu": "AMD EPYC", "cpu_capability": "AVX2", "torch": "2.13.0+cpu", "commit": "f31eca7"}
    segments = [{"from_step": 0, "machine": machine, "differs": []},
                {"from_step": 100_352, "machine": {**machine, "cpu_capability": "AVX512"},
                 "differs": ["CPU capability AVX2 -> AVX512"]}]
    (record.parent / "provenance.json").write_text(json.dumps({"format": 1, "segments": segments}))
    progress = _sh(repo, "progress")
    assert progress.returncode == 0, progress.stderr
    lines = progress.stdout.splitlines()
    assert "HalfCheetah-v5  node-rk4  seed 2:          0 of 14,999,552 steps; its record to step 200,000, last 100 " \
           "episodes: return 150.5, length 301.0" in lines
    assert "Humanoid-v5     ppo       seed 1:          0 of 14,999,552 steps" in lines  # no run folder yet
    # the machines, as compare's tables give them: only the one run that has started is read
    machine_lines = [line for line in lines if line.startswith("- Machine ")]
    assert len(machine_lines) == 2, lines
    assert machine_lines[0].startswith("- Machine A (1 run; node-rl commit f31eca7): CPU AMD EPYC (AVX2), device")
    assert machine_lines[1].startswith("- Machine B (1 run; node-rl commit f31eca7): CPU AMD EPYC (AVX512), device")
    assert "- **Resumed elsewhere:** HalfCheetah-v5 node-rk4 seed 2 ran on another machine or versions from step " \
           "100,352." in lines
    assert lines[-1] == "grid: 0 of 179,994,624 steps (0.0%)"


def _stopped_members(repo: Path) -> list[str]:
    """The states of the lanes' processes (each lane's process group) that are stopped (SIGSTOP: state T)."""
    states = []
    for pid in (repo / "results" / "paper-budget" / "grid.pid").read_text().split():
        members = subprocess.run(["pgrep", "-g", pid], capture_output=True, text=True).stdout.split()
        states += [subprocess.run(["ps", "-o", "stat=", "-p", m], capture_output=True, text=True).stdout.strip()
                   for m in members]
    return [state for state in states if state.startswith("T")]


def _staged(repo: Path) -> set[str]:
    return set(subprocess.run(["git", "-C", str(repo), "diff", "--cached", "--name-only"], capture_output=True,
                              text=True, check=True).stdout.split())


def test_snapshot_stages_the_grid_while_it_is_paused_and_leaves_it_training(repo, tmp_path):
    """The python snapshot runs is a wrapper that writes down the lanes' process states when it is called: each
    lane, driver and worker is stopped (T) while the runs are checked, recorded and staged, and none after."""
    wrapper, states = tmp_path / "bin" / "python", tmp_path / "states"
    wrapper.parent.mkdir()
    wrapper.write_text(f"""#!/bin/bash
for group in $(cat {repo}/results/paper-budget/grid.pid); do
  for member in $(pgrep -g "$group"); do ps -o stat= -p "$member"; done
done >> {states}
exec {sys.executable} "$@"
""")
    wrapper.chmod(0o755)
    assert _sh(repo, "start").returncode == 0
    _log_lines(repo, 2)
    leftovers = repo / "results" / "paper-budget" / "Humanoid-v5" / "ppo" / "seed-1" / ".checkpoint.pt.x1.tmp"
    leftovers.write_bytes(b"half a checkpoint")  # as a worker paused in the middle of writing one leaves it
    snapshot = _sh(repo, "snapshot", path=f"{wrapper.parent}:{os.environ['PATH']}")
    assert snapshot.returncode == 0, snapshot.stdout + snapshot.stderr
    assert "commit them; the grid trains on" in snapshot.stdout
    paused = states.read_text().split()
    # 2 lanes x (the lane's bash, the stand-in driver), at each call
    assert len(paused) >= 4 and all(state.startswith("T") for state in paused), paused
    staged = _staged(repo)
    assert {"results/paper-budget/Humanoid-v5/ppo/seed-1/summary.json",
            "results/paper-budget/Humanoid-v5/node-rk4/seed-1/summary.json"} <= staged
    assert not [name for name in staged if name.endswith((".tmp", "grid.pid", "grid.log")) or "grid.claims" in name]
    assert _lanes_alive(repo) and not _stopped_members(repo)  # paused for the snapshot only
    assert len(_log_lines(repo, 2)) == 2  # neither run was stopped or started again
    assert _sh(repo, "stop").returncode == 0


def test_a_snapshot_that_fails_resumes_the_lanes(repo):
    assert _sh(repo, "start").returncode == 0
    _log_lines(repo, 2)
    (repo / "results" / "paper-budget" / "Humanoid-v5" / "ppo" / "seed-1" / "summary.json").write_text("{not json")
    snapshot = _sh(repo, "snapshot")
    assert snapshot.returncode == 1 and "summary.json" in snapshot.stderr
    assert not _staged(repo)
    assert _lanes_alive(repo) and not _stopped_members(repo)
    assert _sh(repo, "stop").returncode == 0


def test_snapshot_never_stages_a_checkpoint_ahead_of_its_summary_and_resumes_the_lanes(repo):
    """A running run whose summary.json names a step its checkpoint is not at (a worker paused between the two
    writes; here at every pause, as the stand-in has no checkpoint) is not staged: the lanes go on."""
    assert _sh(repo, "start").returncode == 0
    _log_lines(repo, 2)
    summary = repo / "results" / "paper-budget" / "Humanoid-v5" / "ppo" / "seed-1" / "summary.json"
    summary.write_text(json.dumps({"status": "running", "total_timesteps": 20_480}))
    snapshot = _sh(repo, "snapshot")
    assert snapshot.returncode == 1
    assert "a run was between its checkpoint and its summary.json at each of 5 pauses" in snapshot.stdout
    assert "paused between its checkpoint and its summary.json: " in snapshot.stderr
    assert str(summary.parent) in snapshot.stderr
    assert not _staged(repo)
    assert _lanes_alive(repo) and not _stopped_members(repo)
    assert _sh(repo, "stop").returncode == 0


def test_snapshot_says_so_when_nothing_is_running(repo):
    snapshot = _sh(repo, "snapshot")
    assert snapshot.returncode == 1 and "the grid is not running" in snapshot.stdout
