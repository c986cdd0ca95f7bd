"""Issue 30, item 4: what a budget comes to is said, once, at the start: a budget that is not a whole
number of updates, and a resume of a finished run (which touches nothing in the folder)."""

import pytest

from node_rl.ppo.config import rounding_notice
from node_rl.ppo.config import PPOConfig

from ppo_helpers import TINY, event_files, read_summary, run_cli, stderr_lines, train_tiny_run


def test_the_rounding_notice_says_what_is_trained():
    config = PPOConfig(env_id="Acrobot-v1", num_envs=8, num_steps=128, total_timesteps=10_000)
    assert rounding_notice(config) == ("--total-timesteps 10,000 is not a whole number of 1,024-step updates "
                                       "(8 envs x 128 steps): training 9,216 steps (9 updates)")
    assert rounding_notice(PPOConfig(env_id="Acrobot-v1", num_envs=1, num_steps=2048, total_timesteps=3000)) == (
        "--total-timesteps 3,000 is not a whole number of 2,048-step updates (1 env x 2,048 steps): "
        "training 2,048 steps (1 update)")
    assert rounding_notice(PPOConfig(env_id="Acrobot-v1", num_envs=8, num_steps=128, total_timesteps=9216)) is None


def test_a_rounded_budget_is_said_once_on_stderr(tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert run_cli(["--env-id", "CartPole-v1", "--policy", "mlp", *TINY, "--total-timesteps", 80,
                    "--run-dir", run_dir]) == 0
    notices = [line for line in stderr_lines(capsys.readouterr().err) if "whole number" in line]
    assert notices == ["--total-timesteps 80 is not a whole number of 32-step updates (2 envs x 16 steps): "
                       "training 64 steps (2 updates)"]
    assert read_summary(run_dir)["total_timesteps"] == 64


def test_a_whole_budget_says_nothing(tmp_path, capsys):
    train_tiny_run(tmp_path / "run", steps=64)
    assert "whole number" not in capsys.readouterr().err


def folder_contents(run_dir) -> dict:
    return {path.name: path.read_bytes() for path in run_dir.iterdir() if path.name != ".lock"}


@pytest.mark.parametrize("budget", [[], ["--total-timesteps", "80"]])  # 80: not one more 32-step update
def test_resuming_a_finished_run_says_there_is_nothing_to_train(tmp_path, capsys, budget):
    run_dir = train_tiny_run(tmp_path / "run", steps=64)
    before = folder_contents(run_dir)
    capsys.readouterr()
    assert run_cli(["--resume", run_dir, *budget]) == 0
    err = stderr_lines(capsys.readouterr().err)
    assert err == [f"nothing to train: {run_dir} is finished at 64 steps; pass a larger --total-timesteps "
                   "(at least 96 for one more update)"], err
    # Nothing in the folder changed: no new TensorBoard events file, no provenance segment, the same summary.
    assert len(event_files(run_dir)) == 1
    assert folder_contents(run_dir) == before


def test_a_finished_run_still_resumes_to_a_larger_budget(tmp_path, capsys):
    run_dir = train_tiny_run(tmp_path / "run", steps=64)
    assert run_cli(["--resume", run_dir, "--total-timesteps", 96]) == 0
    assert "nothing to train" not in capsys.readouterr().err
    assert read_summary(run_dir)["total_timesteps"] == 96
