"""The PPO command line end to end: every paper environment with both torsos, the run folder it
writes (config, checkpoint, summary, TensorBoard scalars), --help, and the resolved defaults."""

import dataclasses
import json

import numpy as np
import pytest

from node_rl.dataclass_cli import field_docstrings
from node_rl.ppo import PAPER_BUDGETS, PRESETS, PPOConfig
from node_rl.ppo.__main__ import parser
from node_rl.ppo.checkpoint import load_checkpoint
from node_rl.ppo.checks import checked

from ppo_helpers import PAPER_ENVS, TINY, event_files, read_scalars, read_summary, run_cli

ALWAYS_LOGGED = ["charts/episodic_return", "charts/episodic_length", "charts/SPS", "charts/elapsed_time",
                 "losses/value_loss", "losses/policy_loss", "losses/entropy", "losses/approx_kl",
                 "losses/clipfrac"]
POLICIES = {"mlp": ["--policy", "mlp"], "node": ["--policy", "node", "--solver", "rk4"]}


def _mean_of_last(events, n=100) -> float:
    return float(np.mean([e.value for e in events[-n:]]))


@pytest.mark.parametrize("policy", sorted(POLICIES))
@pytest.mark.parametrize("env_id", PAPER_ENVS)
def test_short_run_writes_a_complete_run_folder(tmp_path, capsys, env_id, policy):
    run_dir = tmp_path / "run"
    # 80 steps asked, batch 32: two updates (64 steps) are trained, the remainder is not.
    status = run_cli(["--env-id", env_id, *POLICIES[policy], *TINY, "--total-timesteps", 80,
                      "--max-episode-steps", 10, "--run-dir", run_dir])
    assert status == 0, capsys.readouterr().err
    for name in ("config.json", "summary.json", "checkpoint.pt"):
        assert (run_dir / name).is_file(), name
    assert len(event_files(run_dir)) == 1

    config = json.loads((run_dir / "config.json").read_text())
    assert config["env_id"] == env_id and config["policy"] == policy
    assert config["preset"] == ("classic" if env_id in ("Acrobot-v1", "LunarLander-v3") else "mujoco")
    assert config["num_envs"] == 2 and config["num_steps"] == 16 and config["max_episode_steps"] == 10

    scalars = read_scalars(run_dir)
    for tag in ALWAYS_LOGGED:
        assert tag in scalars, tag
    assert ("ode/nfe" in scalars) == (policy == "node")
    if policy == "node":
        assert all(e.value > 0 for e in scalars["ode/nfe"])
    assert [e.step for e in scalars["losses/value_loss"]] == [32, 64]
    assert [e.step for e in scalars["charts/SPS"]] == [32, 64]

    summary = read_summary(run_dir)
    assert summary["env_id"] == env_id
    assert summary["policy"] == policy
    assert summary["solver"] == ("rk4" if policy == "node" else None)
    assert summary["seed"] == 1
    assert summary["total_timesteps"] == 64
    assert summary["iterations"] == 2
    assert summary["status"] == "finished"
    returns, lengths = scalars["charts/episodic_return"], scalars["charts/episodic_length"]
    # at least 3 episodes per env (32 steps, <= 10 each)
    assert len(returns) == len(lengths) == summary["episodes"] >= 2 * 3
    assert all(1 <= e.value <= 10 for e in lengths)
    assert summary["final_return"] == pytest.approx(_mean_of_last(returns), rel=1e-5, abs=1e-5)
    assert summary["final_ep_len"] == pytest.approx(_mean_of_last(lengths), rel=1e-6)
    assert summary["elapsed_s"] > 0
    assert summary["sps"] == pytest.approx(64 / summary["elapsed_s"], rel=1e-6)

    checkpoint = load_checkpoint(run_dir / "checkpoint.pt")
    assert checkpoint["iteration"] == 2 and checkpoint["global_step"] == 64
    assert "finished: 64 steps" in capsys.readouterr().out


def test_final_return_is_the_mean_of_the_last_100_episodes(tmp_path, capsys):
    run_dir = tmp_path / "run"
    status = run_cli(["--env-id", "CartPole-v1", "--policy", "mlp", "--num-envs", 8, "--num-steps", 128,
                      "--num-minibatches", 2, "--update-epochs", 1, "--total-timesteps", 3072, "--no-progress",
                      "--run-dir", run_dir])
    assert status == 0, capsys.readouterr().err
    returns = read_scalars(run_dir)["charts/episodic_return"]
    assert len(returns) > 100  # precondition: some episodes fell out of the window
    summary = read_summary(run_dir)
    assert summary["episodes"] == len(returns)
    values = [e.value for e in returns]
    assert summary["final_return"] == pytest.approx(np.mean(values[-100:]), rel=1e-6)
    assert summary["final_return"] != pytest.approx(np.mean(values), rel=1e-6)


def test_help_lists_every_config_field_with_its_help(capsys):
    assert run_cli(["--help"]) == 0
    out = capsys.readouterr().out
    fields = [f.name for f in dataclasses.fields(PPOConfig)]
    docs = field_docstrings(PPOConfig)
    assert set(docs) == set(fields)
    actions = {action.dest: action for action in parser()._actions}
    for name in fields:
        flag = "--" + name.replace("_", "-")
        assert flag in out, flag
        assert docs[name].strip(), name
        assert name in actions, name
        assert actions[name].help and actions[name].help.startswith(docs[name]), name
        if isinstance(PPOConfig.__dataclass_fields__[name].default, bool) or name.startswith("normalize_"):
            assert "--no-" + name.replace("_", "-") in out, name


def test_resume_s_help_lists_what_a_resume_may_change_from_the_list_the_check_uses():
    from node_rl.dataclass_cli import flag
    from node_rl.ppo.config import RESUMABLE_OVERRIDES

    resume_help = {action.dest: action for action in parser()._actions}["resume"].help
    listed = resume_help.split("that is: ")[1].rstrip("]").split(", ")
    assert listed == [flag(name) for name in RESUMABLE_OVERRIDES]


def test_default_config_is_node_rk4_on_acrobot_at_the_paper_budget():
    config, _, _ = checked(PPOConfig())
    assert (config.env_id, config.policy, config.solver) == ("Acrobot-v1", "node", "rk4")
    assert config.total_timesteps == 100_352 == PAPER_BUDGETS["Acrobot-v1"]
    assert config.preset == "classic"
    assert config.batch_size == 1024 and config.num_iterations == 98
    assert PPOConfig().resolve("classic").total_timesteps == 100_352


@pytest.mark.parametrize("env_id", PAPER_ENVS)
def test_paper_environments_get_the_paper_budget(env_id):
    config, _, _ = checked(PPOConfig(env_id=env_id, policy="mlp"))
    assert config.total_timesteps == PAPER_BUDGETS[env_id]
    assert config.total_timesteps % config.batch_size == 0  # whole batches: every step is trained


def test_presets_by_environment_family():
    cheetah, _, _ = checked(PPOConfig(env_id="HalfCheetah-v5", policy="mlp"))
    assert cheetah.preset == "mujoco"
    assert (cheetah.num_envs, cheetah.num_steps, cheetah.num_minibatches, cheetah.update_epochs) == (1, 2048, 32, 10)
    assert cheetah.normalize_observation and cheetah.normalize_reward and cheetah.ent_coef == 0.0
    lander, _, _ = checked(PPOConfig(env_id="LunarLander-v3", policy="mlp"))
    assert lander.preset == "classic"
    for name, value in PRESETS["classic"].items():
        if name != "total_timesteps":
            assert getattr(lander, name) == value, name
    # Outside the paper's six: the preset's budget; explicit values win over the preset.
    assert checked(PPOConfig(env_id="CartPole-v1", policy="mlp"))[0].total_timesteps == 500_000
    hopper, _, _ = checked(PPOConfig(env_id="Hopper-v5", policy="mlp", num_envs=4, preset="classic"))
    assert hopper.preset == "classic" and hopper.num_envs == 4 and hopper.total_timesteps == 500_000
    assert checked(PPOConfig(env_id="Hopper-v5", policy="mlp"))[0].total_timesteps == 1_000_000
