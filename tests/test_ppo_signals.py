"""Stop requests from outside: SIGTERM saves like the first Ctrl-C, and neither a terminal's Ctrl-C nor a
scheduler's SIGTERM (both sent to the whole process group) kills the async environment workers before the
checkpoint."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from node_rl.ppo.checkpoint import load_checkpoint

from ppo_helpers import read_summary, wait_until_training

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("vector, signum, to_group", [
    ("sync", signal.SIGTERM, False),
    ("async", signal.SIGINT, True),  # a terminal's Ctrl-C
    ("async", signal.SIGTERM, True),  # timeout, Slurm, Kubernetes: SIGTERM to the whole process group
])
def test_a_stop_request_saves_a_checkpoint(tmp_path, vector, signum, to_group):
    run_dir = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    process = subprocess.Popen(
        [sys.executable, "-m", "node_rl.ppo", "--env-id", "CartPole-v1", "--policy", "mlp", "--vector", vector,
         "--num-envs", "2", "--total-timesteps", "10000000", "--checkpoint-every", "100000", "--no-progress",
         "--run-dir", str(run_dir)],
        cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        wait_until_training(process, run_dir)
        if to_group:  # what a terminal does with Ctrl-C: the workers get it too
            os.killpg(process.pid, signum)
        else:
            process.send_signal(signum)
        _, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.communicate()
    assert process.returncode == 130, err
    assert "Traceback" not in err, err
    assert "interrupted" in err
    summary = read_summary(run_dir)
    assert summary["status"] == "interrupted" and summary["total_timesteps"] > 0
    assert load_checkpoint(run_dir / "checkpoint.pt")["global_step"] == summary["total_timesteps"]
