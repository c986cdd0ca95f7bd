"""Resuming: a run stopped after N updates and resumed ends bit for bit where a straight run ends;
the CLI's --resume extends a run and refuses changed settings; Ctrl-C saves and exits 130."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from node_rl.ppo import PPOConfig, train
from node_rl.ppo.checkpoint import load_checkpoint
from node_rl.ppo.checks import resumed_config

from ppo_helpers import (TINY, TINY_CONFIG, event_files, read_scalars, read_summary, run_cli, stderr_lines,
                         wait_until_training)

REPO = Path(__file__).resolve().parents[1]


def assert_same(a, b, where="") -> None:
    """Equal nested state: tensors by torch.equal, arrays elementwise, everything else by ==."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), where
        for key in a:
            assert_same(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    elif hasattr(a, "shape"):  # numpy
        import numpy as np
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), where
    else:
        assert a == b or (a != a and b != b), where


RESUME_CASES = {
    # classic preset (8 envs x 256 shrunk), shared NODE torso, episodes cut at 10 steps
    "acrobot-node": dict(env_id="Acrobot-v1", policy="node", solver="rk4", max_episode_steps=10,
                         update_epochs=2),
    # mujoco preset: observation normalization and reward scaling on; 7-step episodes end and restart
    # inside the run, and the stop falls mid-episode
    "halfcheetah-mlp": dict(env_id="HalfCheetah-v5", policy="mlp", max_episode_steps=7),
    # Box2D: the world does not pickle, so resuming rebuilds it by replay
    "lunarlander-mlp": dict(env_id="LunarLander-v3", policy="mlp", num_steps=32),
    # --compile: the minibatch loss and its backward run compiled (each session compiles them afresh)
    "halfcheetah-mlp-compiled": dict(env_id="HalfCheetah-v5", policy="mlp", max_episode_steps=7, compile=True),
    "acrobot-node-compiled": dict(env_id="Acrobot-v1", policy="node", solver="rk4", max_episode_steps=10,
                                  update_epochs=2, compile=True),
    # environments in subprocesses: replay state goes through the workers' pipes
    "cartpole-mlp-async": dict(env_id="CartPole-v1", policy="mlp", vector="async", max_episode_steps=12),
}


@pytest.mark.parametrize("case", sorted(RESUME_CASES))
def test_stop_and_resume_equals_a_straight_run(tmp_path, case):
    first, rest = 2, 2
    settings = {**TINY_CONFIG, **RESUME_CASES[case]}
    batch = settings["num_envs"] * settings["num_steps"]
    config = PPOConfig(**settings, total_timesteps=(first + rest) * batch, checkpoint_every=100, seed=3)

    straight = train(PPOConfig(**{**config.__dict__, "run_dir": str(tmp_path / "straight")}))
    assert straight["status"] == "finished" and straight["iterations"] == first + rest
    assert straight["episodes"] > 0  # episodes end and restart inside the run

    split_dir = tmp_path / "split"
    stopped = train(PPOConfig(**{**config.__dict__, "run_dir": str(split_dir)}), stop_after_iterations=first)
    assert stopped["status"] == "interrupted" and stopped["total_timesteps"] == first * batch
    assert read_summary(split_dir)["status"] == "interrupted"
    middle = load_checkpoint(split_dir / "checkpoint.pt")
    assert middle["iteration"] == first and middle["global_step"] == first * batch  # the mid-run checkpoint

    resumed = train(resumed_config(str(split_dir), {}))
    assert resumed["status"] == "finished"
    assert resumed["total_timesteps"] == straight["total_timesteps"] == (first + rest) * batch
    assert resumed["episodes"] == straight["episodes"]
    assert resumed["final_return"] == pytest.approx(straight["final_return"], nan_ok=True)

    a = load_checkpoint(tmp_path / "straight" / "checkpoint.pt")
    b = load_checkpoint(split_dir / "checkpoint.pt")
    assert a["iteration"] == b["iteration"] == first + rest
    assert list(a["model"]) == list(b["model"])
    for name in a["model"]:
        assert torch.equal(a["model"][name], b["model"][name]), name
    assert_same(a["optimizer"], b["optimizer"], "optimizer")
    for key in ("obs_normalizer", "reward_scaler", "episodes", "raw_obs", "obs", "rng", "env_replay"):
        assert_same(a[key], b[key], key)



def test_resumed_log_keeps_every_scalar_of_the_checkpointed_updates(tmp_path):
    """A resumed run's TensorBoard log reads like the straight run's: purging hides only what the stopped
    session logged after its checkpoint, not the scalars of the update the checkpoint holds."""
    config = PPOConfig(**TINY_CONFIG, env_id="Acrobot-v1", policy="mlp", max_episode_steps=10,
                       total_timesteps=4 * 32, checkpoint_every=100)
    train(PPOConfig(**{**config.__dict__, "run_dir": str(tmp_path / "straight")}))
    split_dir = tmp_path / "split"
    train(PPOConfig(**{**config.__dict__, "run_dir": str(split_dir)}), stop_after_iterations=2)
    train(resumed_config(str(split_dir), {}))
    assert len(event_files(split_dir)) == 2
    logs_a, logs_b = read_scalars(tmp_path / "straight"), read_scalars(split_dir)
    assert [e.step for e in logs_a["losses/value_loss"]] == [32, 64, 96, 128]
    for tag in ("losses/value_loss", "losses/policy_loss", "charts/episodic_return"):
        assert [(e.step, e.value) for e in logs_b[tag]] == [(e.step, e.value) for e in logs_a[tag]], tag


def test_cli_resume_extends_a_finished_run(tmp_path, capsys):
    run_dir = tmp_path / "run"
    base = ["--env-id", "CartPole-v1", "--policy", "mlp", *TINY]
    assert run_cli([*base, "--total-timesteps", 64, "--run-dir", run_dir]) == 0
    assert read_summary(run_dir)["total_timesteps"] == 64
    capsys.readouterr()

    assert run_cli(["--resume", run_dir, "--total-timesteps", 128, "--no-progress"]) == 0
    summary = read_summary(run_dir)
    assert summary["status"] == "finished"
    assert summary["total_timesteps"] == 128 and summary["iterations"] == 4 and summary["planned_timesteps"] == 128
    assert load_checkpoint(run_dir / "checkpoint.pt")["iteration"] == 4
    capsys.readouterr()

    # What the run is cannot change on resuming; nothing is trained.
    before = (run_dir / "checkpoint.pt").read_bytes()
    assert run_cli(["--resume", run_dir, "--learning-rate", "0.001", "--total-timesteps", 256]) == 2
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1, lines
    assert "--learning-rate cannot change when resuming" in lines[0]
    assert (run_dir / "checkpoint.pt").read_bytes() == before
    assert read_summary(run_dir)["total_timesteps"] == 128


def test_cli_resume_of_a_folder_without_a_run(tmp_path, capsys):
    assert run_cli(["--resume", tmp_path, "--no-progress"]) == 2
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "not a run folder" in lines[0], lines


def test_ctrl_c_saves_a_checkpoint_and_exits_130(tmp_path):
    run_dir = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    process = subprocess.Popen(
        [sys.executable, "-m", "node_rl.ppo", "--env-id", "CartPole-v1", "--policy", "mlp",
         "--total-timesteps", "10000000", "--checkpoint-every", "100000", "--no-progress", "--run-dir", str(run_dir)],
        cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_until_training(process, run_dir)
        assert not (run_dir / "checkpoint.pt").exists()  # checkpoint_every is far away: only the stop writes it
        process.send_signal(signal.SIGINT)
        out, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 130, err
    assert "Traceback" not in err, err
    assert "interrupted" in err
    checkpoint = load_checkpoint(run_dir / "checkpoint.pt")
    summary = read_summary(run_dir)
    assert summary["status"] == "interrupted"
    assert summary["total_timesteps"] > 0
    assert checkpoint["global_step"] == summary["total_timesteps"]
    assert checkpoint["iteration"] == summary["iterations"] >= 1

    # The interrupted run resumes from that checkpoint for one more update.
    saved = json.loads((run_dir / "config.json").read_text())
    more = summary["total_timesteps"] + saved["num_envs"] * saved["num_steps"]
    resumed = subprocess.run([sys.executable, "-m", "node_rl.ppo", "--resume", str(run_dir), "--total-timesteps",
                              str(more), "--no-progress"], cwd=tmp_path, env=env, capture_output=True, text=True,
                             timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    assert "warning" not in resumed.stderr  # the replayed environments matched their saved state
    summary = read_summary(run_dir)
    assert summary["status"] == "finished" and summary["total_timesteps"] == more
    assert summary["iterations"] == checkpoint["iteration"] + 1


def test_extending_a_run_is_recorded_in_its_config(tmp_path):
    run_dir = tmp_path / "run"
    train(PPOConfig(**TINY_CONFIG, env_id="CartPole-v1", policy="mlp", total_timesteps=64, run_dir=str(run_dir)))
    train(resumed_config(str(run_dir), {"total_timesteps": 128}))
    # A later resume without the flag keeps the extended budget: config.json is the one record.
    assert resumed_config(str(run_dir), {}).total_timesteps == 128
    assert read_summary(run_dir)["total_timesteps"] == 128


def test_default_run_folders_are_never_shared(tmp_path):
    from node_rl.ppo.run_folder import RunFolder
    base = tmp_path / "runs" / "same-second"
    first, second = RunFolder.claim_new(base), RunFolder.claim_new(base)
    assert first.path != second.path and first.path.is_dir() and second.path.is_dir()
