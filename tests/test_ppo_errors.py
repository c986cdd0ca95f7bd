"""Bad requests exit with status 2 and one line saying what is wrong, before anything is trained;
a diverging run stops with status 1, keeping its last good checkpoint."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from node_rl.ppo import PPOConfig, TrainingStopped, resumed_config, train
from node_rl.ppo.checkpoint import load_checkpoint

from ppo_helpers import TINY, TINY_CONFIG, event_files, read_summary, run_cli, stderr_lines
from tiny_envs import (HUGE_REWARD_ID, INF_FIRST_OBSERVATION_ID, NAN_OBSERVATION_ID, NAN_REWARD_ID,
                       TEXT_OBS_ID)

REPO = Path(__file__).resolve().parents[1]

BAD_REQUESTS = {
    "unknown-env": (["--env-id", "Acrobot-v2"], "did you mean Acrobot-v1"),
    "unsupported-observations": (["--env-id", TEXT_OBS_ID], "unsupported observation space"),
    "minibatches-not-dividing": (["--num-minibatches", "3"], "--num-minibatches 3 does not divide the batch of 32"),
    "zero-envs": (["--num-envs", "0"], "--num-envs must be a positive integer"),
    "negative-budget": (["--total-timesteps", "-1"], "--total-timesteps must be a positive integer"),
    "zero-steps": (["--num-steps", "0"], "--num-steps must be a positive integer"),
    "zero-episode-limit": (["--max-episode-steps", "0"], "--max-episode-steps must be a positive integer"),
    "unknown-solver": (["--solver", "rk5"], "rk4"),
    "malformed-seed": (["--seed", "abc"], "--seed"),
    "malformed-int": (["--num-envs", "2.5"], "argument --num-envs: expected int or none, got '2.5'"),
    "bool-flag-with-a-value": (["--normalize-reward", "maybe"], "unrecognized arguments: maybe"),
    "budget-below-one-batch": (["--total-timesteps", "10"], "less than one batch"),
    "unknown-policy": (["--policy", "transformer"], "--policy must be one of mlp, node"),
    "unknown-vector-mode": (["--vector", "threads"], "--vector must be one of sync, async"),
    "unknown-preset": (["--preset", "atari"], "preset must be one of"),
    "gamma-above-one": (["--gamma", "1.5"], "--gamma must lie in [0, 1]"),
    "nan-learning-rate": (["--learning-rate", "nan"], "--learning-rate must be a positive finite number"),
    "negative-entropy-coef": (["--ent-coef", "-0.1"], "--ent-coef must be a non-negative finite number"),
    "steps-for-adaptive-solver": (["--solver", "dopri5", "--ode-steps", "4"], "adaptive"),
    "unknown-flag": (["--learning-rte", "0.1"], "unrecognized arguments: --learning-rte"),
    "huge-budget": (["--total-timesteps", "1e26"], "--total-timesteps must be at most 1,000,000,000,000"),
    "huge-budget-digits": (["--total-timesteps", "1" + "0" * 26], "got 100,000,000,000,000,000,000,000,000"),
    "fractional-scientific": (["--num-envs", "2.5e0"], "argument --num-envs: expected int or none, got '2.5e0'"),
    # Settings the run would silently ignore (issue 10, item 5)
    "solver-with-mlp": (["--policy", "mlp", "--solver", "rk5"], "--solver only applies to --policy node"),
    "default-solver-named-with-mlp": (["--policy", "mlp", "--solver", "rk4"], "--solver only applies to --policy node"),
    "adjoint-with-mlp": (["--policy", "mlp", "--adjoint", "sideways"], "--adjoint only applies to --policy node"),
    "ode-settings-with-mlp": (["--policy", "mlp", "--ode-steps", "3", "--latent-dim", "8"],
                              "--latent-dim, --ode-steps only apply to --policy node"),
    "tolerance-with-fixed-step": (["--solver", "rk4", "--rtol", "1e-6"],
                                  "--rtol only applies to adaptive or implicit solvers; rk4 takes fixed steps"),
    "reward-clip-without-scaling": (["--no-normalize-reward", "--reward-clip", "5"],
                                    "--reward-clip only applies with --normalize-reward"),
    "observation-clip-without-normalization": (["--no-normalize-observation", "--observation-clip", "5"],
                                               "--observation-clip only applies with --normalize-observation"),
}


def assert_one_line_error(capsys, phrase):
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1, lines
    assert lines[0].startswith("python -m node_rl.ppo: error: "), lines[0]
    assert phrase in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize("case", sorted(BAD_REQUESTS))
def test_bad_request_exits_2_with_one_line(tmp_path, capsys, case):
    flags, phrase = BAD_REQUESTS[case]
    run_dir = tmp_path / "run"
    argv = ["--env-id", "CartPole-v1", *TINY, "--total-timesteps", 64, "--run-dir", run_dir, *flags]
    assert run_cli(argv) == 2
    assert_one_line_error(capsys, phrase)
    assert not run_dir.exists()  # nothing was trained, nothing written


def test_unknown_solver_lists_the_available_ones(capsys):
    assert run_cli(["--solver", "rk5", "--no-progress"]) == 2
    line = assert_one_line_error(capsys, "'rk5'")
    assert "Did you mean 'rk4'" in line and "dopri5" in line


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_on_a_cpu_only_machine(tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert run_cli(["--env-id", "CartPole-v1", *TINY, "--total-timesteps", 64, "--run-dir", run_dir,
                    "--device", "cuda"]) == 2
    assert_one_line_error(capsys, "--device cuda was asked for but torch sees no CUDA device")
    assert not run_dir.exists()


def test_negative_seed_is_a_bad_request(tmp_path, capsys):
    """Gymnasium refuses negative seeds; the check must come before the run folder is made."""
    run_dir = tmp_path / "run"
    assert run_cli(["--env-id", "CartPole-v1", *TINY, "--total-timesteps", 64, "--run-dir", run_dir,
                    "--seed", "-1"]) == 2
    assert_one_line_error(capsys, "--seed")
    assert not (run_dir / "config.json").exists()


def test_registered_but_unmakeable_env_is_a_bad_request(tmp_path, capsys):
    """Ant-v2 is registered (and suggested for Acrobot-v2) but needs mujoco-py: one line, status 2."""
    run_dir = tmp_path / "run"
    assert run_cli(["--env-id", "Ant-v2", *TINY, "--total-timesteps", 64, "--run-dir", run_dir]) == 2
    assert_one_line_error(capsys, "Ant-v2")
    assert not run_dir.exists()


def test_existing_run_folder_is_not_overwritten(tmp_path, capsys):
    run_dir = tmp_path / "run"
    argv = ["--env-id", "CartPole-v1", "--policy", "mlp", *TINY, "--total-timesteps", 32, "--run-dir", run_dir]
    assert run_cli(argv) == 0
    before = (run_dir / "checkpoint.pt").read_bytes()
    capsys.readouterr()
    assert run_cli(argv) == 2
    assert_one_line_error(capsys, "already holds a run; continue it with --resume")
    assert (run_dir / "checkpoint.pt").read_bytes() == before


def test_integer_flags_take_exact_scientific_notation(tmp_path):
    run_dir = tmp_path / "run"
    assert run_cli(["--env-id", "CartPole-v1", "--policy", "mlp", *TINY, "--total-timesteps", "6.4e1",
                    "--run-dir", run_dir]) == 0
    assert read_summary(run_dir)["total_timesteps"] == 64


def test_the_python_api_refuses_ignored_settings_too(tmp_path):
    with pytest.raises(ValueError, match="--solver only applies to --policy node"):
        train(PPOConfig(**TINY_CONFIG, env_id="CartPole-v1", policy="mlp", solver="dopri5",
                        run_dir=str(tmp_path / "run")))
    assert not (tmp_path / "run").exists()


def test_tolerances_are_accepted_where_a_solver_reads_them(tmp_path):
    """Implicit fixed-step methods use rtol/atol for Newton's iteration: not an ignored setting."""
    for solver in ("dopri5", "backward_euler"):
        run_dir = tmp_path / solver
        assert run_cli(["--env-id", "CartPole-v1", *TINY, "--total-timesteps", 32, "--solver", solver,
                        "--rtol", "1e-3", "--run-dir", run_dir]) == 0


def test_train_raises_value_error_for_a_bad_config(tmp_path):
    with pytest.raises(ValueError, match="--num-envs must be a positive integer"):
        train(PPOConfig(env_id="CartPole-v1", num_envs=0, run_dir=str(tmp_path / "run")))
    assert not (tmp_path / "run").exists()


def test_command_line_process_exits_2_with_one_line(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    result = subprocess.run([sys.executable, "-m", "node_rl.ppo", "--env-id", "Nope-v0"], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    lines = stderr_lines(result.stderr)
    assert len(lines) == 1, lines
    assert "unknown environment id 'Nope-v0'" in lines[0]
    assert not (tmp_path / "runs").exists()


# -- divergence ------------------------------------------------------------------------------

def nan_config(run_dir, env_id=NAN_REWARD_ID, **settings):
    # The tiny env turns its reward (or observation) bad at its 40th step: inside update 3 (steps 33-48 of each env).
    settings = {"policy": "mlp", **settings}
    return PPOConfig(**TINY_CONFIG, env_id=env_id, total_timesteps=10 * 32, checkpoint_every=1,
                     run_dir=str(run_dir), **settings)


def assert_last_good_checkpoint(run_dir, failing_update):
    checkpoint = load_checkpoint(run_dir / "checkpoint.pt")
    assert checkpoint["iteration"] == failing_update - 1
    for name, tensor in checkpoint["model"].items():
        assert torch.isfinite(tensor).all(), name
    assert read_summary(run_dir)["status"] == "diverged"


def test_non_finite_loss_stops_training_keeping_the_last_good_checkpoint(tmp_path):
    """Finite rewards of 3e38, unscaled, overflow the float32 returns: the loss is nan although no input was."""
    run_dir = tmp_path / "run"
    with pytest.raises(TrainingStopped, match=r"training stopped at update 3 .*the PPO loss became nan") as stop:
        train(nan_config(run_dir, HUGE_REWARD_ID, normalize_reward=False))
    assert str(run_dir / "checkpoint.pt") in str(stop.value)
    assert_last_good_checkpoint(run_dir, 3)


@pytest.mark.parametrize("env_id, policy, phrase", [
    (NAN_REWARD_ID, "mlp", "non-finite reward (nan)"),
    (NAN_OBSERVATION_ID, "mlp", "non-finite observation (nan)"),  # a Discrete head: multinomial raised before
    (NAN_OBSERVATION_ID, "node", "non-finite observation (nan)"),
])
def test_non_finite_environment_data_stops_training_as_diverged(tmp_path, env_id, policy, phrase):
    run_dir = tmp_path / "run"
    with pytest.raises(TrainingStopped) as stop:
        train(nan_config(run_dir, env_id, policy=policy))
    message = str(stop.value)
    assert "training stopped at update 3" in message and phrase in message, message
    assert f"environment 0 of {env_id}" in message and "at step 80" in message, message  # 2 envs: step 40 is 80
    assert_last_good_checkpoint(run_dir, 3)
    checkpoint = load_checkpoint(run_dir / "checkpoint.pt")
    assert torch.isfinite(torch.as_tensor(checkpoint["obs_normalizer"]["mean"])).all()  # statistics kept clean
    summary = read_summary(run_dir)  # of the saved state, not of the steps collected since
    assert summary["total_timesteps"] == checkpoint["global_step"] == 64
    assert summary["episodes"] == checkpoint["episodes"]["finished"]


def test_a_non_finite_first_observation_exits_1_before_training(tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert run_cli(["--env-id", INF_FIRST_OBSERVATION_ID, "--policy", "mlp", *TINY, "--total-timesteps", 64,
                    "--run-dir", run_dir]) == 1
    line = assert_one_line_error(capsys, "training could not start: environment 0 of")
    assert "non-finite observation (inf) at step 0" in line
    assert read_summary(run_dir)["status"] == "diverged"


def test_non_finite_loss_exits_1_from_the_command_line(tmp_path, capsys):
    run_dir = tmp_path / "run"
    status = run_cli(["--env-id", HUGE_REWARD_ID, "--policy", "node", *TINY, "--total-timesteps", 320,
                      "--no-normalize-reward", "--checkpoint-every", 1, "--run-dir", run_dir])
    assert status == 1
    line = assert_one_line_error(capsys, "the PPO loss became nan")
    assert "update 3" in line
    assert_last_good_checkpoint(run_dir, 3)
    # The summary is that of the last checkpoint (update 2, 64 steps), not of the 96 steps collected when
    # update 3 failed: summary.json and checkpoint.pt agree (issue 10, item 10).
    summary = read_summary(run_dir)
    assert summary["iterations"] == 2 and summary["total_timesteps"] == 64 and summary["final_return"] is None
    checkpoint = load_checkpoint(run_dir / "checkpoint.pt")
    assert summary["elapsed_s"] == pytest.approx(checkpoint["elapsed_s"], abs=0.05)


def test_a_corrupt_checkpoint_is_a_bad_request(tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert run_cli(["--env-id", "CartPole-v1", "--policy", "mlp", *TINY, "--total-timesteps", 32,
                    "--run-dir", run_dir]) == 0
    (run_dir / "checkpoint.pt").write_bytes(b"not a checkpoint")
    capsys.readouterr()
    assert run_cli(["--resume", run_dir, "--total-timesteps", 64]) == 2
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "cannot read the checkpoint" in lines[0], lines


def test_a_run_dir_that_is_a_file_is_a_bad_request(tmp_path, capsys):
    blocker = tmp_path / "taken"
    blocker.write_text("a file, not a folder")
    assert run_cli(["--env-id", "CartPole-v1", "--policy", "mlp", *TINY, "--run-dir", blocker / "run"]) == 2
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "cannot write the run folder" in lines[0], lines


def test_a_non_finite_ode_state_stops_training_keeping_the_last_good_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    config = PPOConfig(**TINY_CONFIG, env_id="CartPole-v1", policy="node", solver="rk4", total_timesteps=4 * 32,
                       run_dir=str(run_dir))
    train(config, stop_after_iterations=1)
    # A field whose output layer sums 64 terms of 1e38 overflows float32: the solver reports a non-finite state.
    checkpoint_path = run_dir / "checkpoint.pt"
    state = load_checkpoint(checkpoint_path)
    state["model"]["shared_torso.field.output.weight"].fill_(1e38)
    torch.save(state, checkpoint_path)
    with pytest.raises(TrainingStopped, match=r"training stopped at update 2 .*non-finite"):
        train(resumed_config(str(run_dir), {}))
    assert read_summary(run_dir)["status"] == "diverged"
    assert load_checkpoint(checkpoint_path)["iteration"] == 1


def test_a_reused_folder_forgets_the_failed_run_before_it(tmp_path):
    """A run that stopped before its first checkpoint leaves events and a summary; the next run in the
    folder must not show them in its curves or table."""
    run_dir = tmp_path / "run"
    with pytest.raises(RuntimeError):  # TrainingStopped is one
        train(PPOConfig(**TINY_CONFIG, env_id=INF_FIRST_OBSERVATION_ID, policy="mlp", total_timesteps=64,
                        run_dir=str(run_dir)))
    assert len(event_files(run_dir)) == 1 and read_summary(run_dir)["status"] != "finished"
    stale = event_files(run_dir)[0]
    train(PPOConfig(**TINY_CONFIG, env_id="CartPole-v1", policy="mlp", total_timesteps=64, run_dir=str(run_dir)))
    assert stale not in event_files(run_dir) and len(event_files(run_dir)) == 1
    summary = read_summary(run_dir)
    assert summary["env_id"] == "CartPole-v1" and summary["status"] == "finished"
