"""kill -9 loses nothing but the update in flight: the run resumes from its last checkpoint and ends in
the state an uninterrupted run of the same seed reaches (on CPU, bit for bit). And while a process trains
in a folder, no second one may (issue 10, item 10 and the kill test)."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

from node_rl.ppo import PPOConfig, train
from node_rl.ppo.checkpoint import load_checkpoint

from ppo_helpers import read_summary, run_cli, stderr_lines

REPO = Path(__file__).resolve().parents[1]
SETTINGS = dict(env_id="CartPole-v1", policy="mlp", num_envs=2, num_steps=64, num_minibatches=4, update_epochs=2,
                total_timesteps=80 * 128, checkpoint_every=1, seed=3)
FLAGS = [f"--{name.replace('_', '-')}={value}" for name, value in SETTINGS.items()] + ["--no-progress"]


def start_training(run_dir: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen([sys.executable, "-m", "node_rl.ppo", *FLAGS, "--run-dir", str(run_dir)],
                            cwd=run_dir.parent, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def wait_for_checkpoint(process, run_dir: Path, iteration: int, timeout_s: float = 120.0) -> int:
    deadline = time.monotonic() + timeout_s
    while True:
        assert process.poll() is None, f"the run ended before it could be stopped: {process.communicate()}"
        assert time.monotonic() < deadline, "no checkpoint in time"
        if (run_dir / "checkpoint.pt").is_file():
            reached = load_checkpoint(run_dir / "checkpoint.pt")["iteration"]  # atomic writes: always whole
            if reached >= iteration:
                return reached
        time.sleep(0.01)


def kill(process) -> None:
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGKILL)
    process.communicate()


def test_kill_9_then_resume_ends_where_an_uninterrupted_run_does(tmp_path):
    straight = tmp_path / "straight"
    train(PPOConfig(**SETTINGS, progress=False, run_dir=str(straight)))

    killed = tmp_path / "killed"
    process = start_training(killed)
    try:
        wait_for_checkpoint(process, killed, iteration=3)
    finally:
        kill(process)
    assert process.returncode == -signal.SIGKILL
    stopped_at = load_checkpoint(killed / "checkpoint.pt")["iteration"]
    assert 3 <= stopped_at < 80
    assert read_summary(killed)["status"] == "running"  # what a killed run leaves: nobody could write more

    assert run_cli(["--resume", killed]) == 0  # the kernel dropped the dead process's lock
    assert read_summary(killed)["status"] == "finished"
    a, b = load_checkpoint(straight / "checkpoint.pt"), load_checkpoint(killed / "checkpoint.pt")
    assert a["iteration"] == b["iteration"] == 80 and a["global_step"] == b["global_step"]
    for name in a["model"]:
        assert torch.equal(a["model"][name], b["model"][name]), name
    for key, value in a["optimizer"]["state"].items():
        for name, tensor in value.items():
            assert torch.equal(tensor, b["optimizer"]["state"][key][name]), (key, name)
    assert torch.equal(torch.as_tensor(a["obs_normalizer"]["mean"]), torch.as_tensor(b["obs_normalizer"]["mean"]))
    assert a["episodes"]["recent_returns"] == b["episodes"]["recent_returns"]


def test_a_folder_in_use_is_refused_to_a_second_process(tmp_path, capsys):
    run_dir = tmp_path / "run"
    process = start_training(run_dir)
    try:
        wait_for_checkpoint(process, run_dir, iteration=1)
        assert run_cli(["--resume", run_dir]) == 2
        lines = stderr_lines(capsys.readouterr().err)
        assert len(lines) == 1 and "is in use by another training process" in lines[0], lines
        assert f"pid {process.pid}" in lines[0], lines
        assert run_cli(["--env-id", "CartPole-v1", "--policy", "mlp", "--run-dir", run_dir, "--no-progress"]) == 2
        assert "is in use by another training process" in capsys.readouterr().err
        assert process.poll() is None  # the first run trains on, untouched
    finally:
        kill(process)
