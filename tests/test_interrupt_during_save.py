"""A second Ctrl-C (or SIGTERM) while a checkpoint or summary.json is being written waits for the write, then
stops as a stop request does: exit 130, status interrupted, no traceback, and a checkpoint that loads and
resumes (issue 38, item 9: torch.save cut short by a KeyboardInterrupt failed the run with a RuntimeError).
Outside a write, a second Ctrl-C still stops at once.

The write is held on purpose: the training subprocess runs ``python -m node_rl.ppo`` through the script
below, which holds one moment (in a sleep, where a signal's handler runs as it would in a slow write)
until the test has sent its signals."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from node_rl.ppo.checkpoint import load_checkpoint

from ppo_helpers import TINY, read_summary, run_cli, stderr_lines

REPO = Path(__file__).resolve().parents[1]
BATCH = 32  # TINY's 2 environments x 16 steps
FLAGS = ["--env-id", "CartPole-v1", "--policy", "mlp", *TINY, "--checkpoint-every", "1",
         "--total-timesteps", str(100 * BATCH), "--seed", "5"]
STOPPED = "stopped; the last checkpoint and summary.json are in the run folder"  # __main__'s second-Ctrl-C line

HOLDING_CLI = r'''
import json, sys, time
from pathlib import Path
import torch

marks, moment = Path(sys.argv.pop(1)), sys.argv.pop(1)


def hold():
    (marks / "held").touch()
    deadline = time.monotonic() + 60
    while not (marks / "released").exists() and time.monotonic() < deadline:
        time.sleep(0.01)


if moment == "checkpoint":  # the second checkpoint, after its first bytes: torch.save half done
    real_save, saves = torch.save, []

    class HeldStream:
        def __init__(self, stream):
            self.stream, self.writes = stream, 0

        def write(self, data):
            self.writes += 1
            if self.writes == 2:
                hold()
            return self.stream.write(data)

        def __getattr__(self, name):
            return getattr(self.stream, name)

    def save(state, stream, *args, **kwargs):
        saves.append(None)
        return real_save(state, HeldStream(stream) if len(saves) == 2 else stream, *args, **kwargs)

    torch.save = save
elif moment == "summary":  # the summary.json that a stop writes last
    real_dumps = json.dumps

    def dumps(value, *args, **kwargs):
        if isinstance(value, dict) and value.get("status") == "interrupted":
            hold()
        return real_dumps(value, *args, **kwargs)

    json.dumps = dumps
elif moment == "update":  # inside the third update (two optimizer steps an update), after two checkpoints
    steps = []

    def before_step(optimizer, args, kwargs):
        steps.append(None)
        if len(steps) == 5:
            hold()

    from torch.optim.optimizer import register_optimizer_step_pre_hook
    register_optimizer_step_pre_hook(before_step)

from node_rl.ppo.__main__ import main
raise SystemExit(main())
'''


def wait_for(path: Path, process, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert process.poll() is None, f"the run ended before {path.name}: {process.communicate()}"
        assert time.monotonic() < deadline, f"no {path.name} in time"
        time.sleep(0.01)


def stop_twice(tmp_path: Path, moment: str, signum: int):
    """Trains with ``moment`` held, sends ``signum`` twice, the second (at least) while it is held; returns the
    run folder, the exit status, stdout and stderr."""
    run_dir, marks = tmp_path / "run", tmp_path / "marks"
    marks.mkdir()
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    process = subprocess.Popen([sys.executable, "-c", HOLDING_CLI, str(marks), moment, *FLAGS, "--run-dir",
                                str(run_dir)], cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, start_new_session=True)
    try:
        if moment == "summary":  # the first request makes the stop that writes it
            wait_for(run_dir / "checkpoint.pt", process)
            process.send_signal(signum)
            wait_for(marks / "held", process)
        else:
            wait_for(marks / "held", process)
            process.send_signal(signum)
        time.sleep(0.5)  # each handler runs at once: the main thread sleeps in 10 ms steps
        process.send_signal(signum)
        time.sleep(0.5)
        (marks / "released").touch()
        out, err = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.communicate()
    return run_dir, process.returncode, out, err


@pytest.mark.parametrize("moment, signum", [
    pytest.param("checkpoint", signal.SIGINT, id="ctrl-c-twice-in-torch.save"),  # the case
    pytest.param("checkpoint", signal.SIGTERM, id="sigterm-twice-in-torch.save"),
    pytest.param("summary", signal.SIGINT, id="ctrl-c-twice-in-the-last-summary"),
    # outside a write, the second Ctrl-C stops at once, inside the update
    pytest.param("update", signal.SIGINT, id="ctrl-c-twice-in-an-update"),
])
def test_a_second_stop_request_waits_for_the_write(tmp_path, moment, signum):
    run_dir, status, out, err = stop_twice(tmp_path, moment, signum)

    assert status == 130, err
    assert "Traceback" not in err and "Error" not in err, err
    if signum == signal.SIGINT:  # the second Ctrl-C stops now (after the write): __main__'s line
        assert stderr_lines(err)[-1] == STOPPED, err
    else:  # a SIGTERM only repeats the request: the stop's own summary line
        assert out.startswith("interrupted: "), (out, err)
    summary, checkpoint = read_summary(run_dir), load_checkpoint(run_dir / "checkpoint.pt")
    assert summary["status"] == "interrupted", summary
    assert summary["iterations"] == checkpoint["iteration"] and summary["total_timesteps"] == checkpoint["global_step"]
    if moment in ("checkpoint", "update"):  # the held checkpoint was written whole; the held update is lost
        assert checkpoint["iteration"] == 2, checkpoint["iteration"]

    more = checkpoint["global_step"] + BATCH
    assert run_cli(["--resume", run_dir, "--total-timesteps", more, "--no-progress"]) == 0
    resumed = read_summary(run_dir)
    assert resumed["status"] == "finished" and resumed["total_timesteps"] == more, resumed


def test_a_held_stop_is_raised_when_the_write_ends_and_dropped_when_it_fails():
    from node_rl.ppo.interrupt import StopRequests
    with StopRequests() as stop:
        signal.raise_signal(signal.SIGINT)  # the first request
        assert stop.requested
        finished = []
        with pytest.raises(KeyboardInterrupt):
            with stop.writing():
                signal.raise_signal(signal.SIGINT)
                signal.raise_signal(signal.SIGTERM)
                finished.append("the write")  # reached: neither signal raised inside the block
        assert finished == ["the write"]
        with pytest.raises(OSError):  # the write's own error, not the stop that came during it
            with stop.writing():
                signal.raise_signal(signal.SIGINT)
                raise OSError("disk full")
        with stop.writing():  # nothing held from before
            pass
        signal.raise_signal(signal.SIGTERM)  # a SIGTERM only repeats the request
        with pytest.raises(KeyboardInterrupt):  # outside a write, a second Ctrl-C stops at once
            signal.raise_signal(signal.SIGINT)
