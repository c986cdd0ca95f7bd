"""A checkpoint's fields are checked, each for its type and range, before any reader uses them (issue 38,
item 6): a crafted ``obs_normalizer='x'``, a bad RNG state, NaN weights or ``global_step=-5`` is one line
naming the field, exit 2, from a resume, ``evaluate``, ``compare --runs`` and ``load_policy`` alike, and the
run folder stays byte for byte as it was (its .lock included)."""

from __future__ import annotations

import copy
import math
import shutil
from pathlib import Path

import pytest
import torch

import node_rl
from node_rl.compare.__main__ import main as compare_main
from node_rl.evaluate import main as evaluate_main

from ppo_helpers import run_cli, stderr_lines, train_tiny_run

READERS = ("resume", "evaluate", "compare", "load_policy")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """``{env_id: (finished run folder, its checkpoint's state)}``: CartPole (Discrete actions) and Pendulum
    (Box actions), two 32-step updates each. Every reader accepts both as written: the rules refuse only what
    node-rl does not write."""
    runs = {}
    for env_id in ("CartPole-v1", "Pendulum-v1"):
        run = train_tiny_run(tmp_path_factory.mktemp("fields") / env_id, steps=64, env_id=env_id)
        runs[env_id] = run, torch.load(run / "checkpoint.pt", weights_only=True)
        accepted = tmp_path_factory.mktemp("accepted") / "RUN"
        shutil.copytree(run, accepted)
        assert evaluate_main([str(accepted), "--episodes", "1"]) == 0
        assert run_cli(["--resume", accepted, "--total-timesteps", 96]) == 0
    return runs


def crafted(trained, tmp_path, env_id: str, change) -> Path:
    """A copy of the finished run whose checkpoint.pt went through ``change(state)``."""
    run, state = trained[env_id]
    copied = tmp_path / "RUN"
    shutil.copytree(run, copied)
    state = copy.deepcopy(state)
    change(state)
    torch.save(state, copied / "checkpoint.pt")
    return copied


def setting(*keys_and_value):
    """The change that sets ``state[k1][k2]... = value`` (the last argument)."""
    *keys, last, value = keys_and_value

    def change(state):
        for key in keys:
            state = state[key]
        state[last] = value
    return change


def filling(*keys_and_value):
    """The change that writes ``value`` into the first element of the tensor ``state[k1][k2]...``."""
    *keys, value = keys_and_value

    def change(state):
        for key in keys:
            state = state[key]
        state.view(-1)[0] = value
    return change


def observations_of_size(size: int):
    """The change that makes every per-observation field ``size`` values wide, consistently."""
    def change(state):
        state["obs"], state["raw_obs"] = torch.zeros(2, size), torch.zeros(2, size)
        state["obs_normalizer"].update(mean=torch.zeros(size, dtype=torch.float64),
                                       var=torch.ones(size, dtype=torch.float64))
    return change


def bytes_of(folder: Path) -> dict[str, bytes]:
    return {str(path.relative_to(folder)): path.read_bytes() for path in sorted(folder.rglob("*")) if path.is_file()}


# (test id, environment, change, what the one line says after "RUN/checkpoint.pt: ")
CASES = [
    ("obs_normalizer-x", "CartPole-v1", setting("obs_normalizer", "x"),
     "obs_normalizer should be a dict with mean, var and count, not 'x'"),
    ("obs_normalizer-mean-length", "CartPole-v1",
     setting("obs_normalizer", "mean", torch.zeros(3, dtype=torch.float64)),
     "obs_normalizer.mean should be a finite float tensor of shape (4,), not a float64 tensor of shape (3,)"),
    ("obs_normalizer-var-negative", "CartPole-v1", filling("obs_normalizer", "var", -1.0),
     "obs_normalizer.var should be a finite non-negative float tensor of shape (4,), not a float64 tensor of "
     "shape (4,) holding negative values"),
    ("obs_normalizer-count-string", "CartPole-v1", setting("obs_normalizer", "count", "66"),
     "obs_normalizer.count should be a positive finite number, not '66'"),
    ("rng-shape", "CartPole-v1", setting("rng", "torch", torch.zeros(10, dtype=torch.uint8)),
     f"rng['torch'] should be a uint8 tensor of shape {tuple(torch.get_rng_state().shape)}, not a uint8 tensor of "
     "shape (10,)"),
    ("rng-dtype", "CartPole-v1", setting("rng", "torch", torch.get_rng_state().to(torch.int64)),
     f"rng['torch'] should be a uint8 tensor of shape {tuple(torch.get_rng_state().shape)}, not an int64 tensor"),
    ("rng-content", "CartPole-v1", setting("rng", "torch", torch.full_like(torch.get_rng_state(), 255)),
     "rng['torch'] should be a state torch's CPU generator accepts, not one it refuses"),
    ("rng-cuda-type", "CartPole-v1", setting("rng", "cuda", "x"),
     "rng['cuda'] should be a list of each CUDA device's generator state, not 'x'"),
    ("episodes-type", "CartPole-v1", setting("episodes", [1, 2]),
     "episodes should be a dict with returns, lengths, finished, recent_returns and recent_lengths, not a list of "
     "2 items"),
    ("episodes-lengths-shape", "CartPole-v1", setting("episodes", "lengths", torch.zeros(3, dtype=torch.int64)),
     "episodes.lengths should be a non-negative integer tensor of shape (2,), not an int64 tensor of shape (3,)"),
    ("episodes-recent-return-string", "CartPole-v1", setting("episodes", "recent_returns", ["12"]),
     "episodes.recent_returns[0] should be a finite number, not '12'"),
    ("env_replay-type", "CartPole-v1", setting("env_replay", "x"),
     "env_replay should be a list of 2 environments' replay states (one per row of obs), not 'x'"),
    ("env_replay-length", "CartPole-v1", lambda state: state["env_replay"].pop(),
     "env_replay should be a list of 2 environments' replay states (one per row of obs), not a list of 1 item"),
    ("env_replay-rng-state", "CartPole-v1", setting("env_replay", 0, "start", "rng_state", "state", "state", "x"),
     "env_replay[0].start.rng_state should be the state of a NumPy bit generator"),
    ("env_replay-action-type", "CartPole-v1", setting("env_replay", 0, "actions", [1]),
     "env_replay[0].actions[0] should be a tensor, not 1"),
    ("env_replay-action-discrete", "CartPole-v1", setting("env_replay", 0, "actions", 0, torch.tensor(5)),
     "env_replay[0].actions[0] should be an action of Discrete(2), not an int64 tensor of shape ()"),
    ("env_replay-action-box", "Pendulum-v1", setting("env_replay", 0, "actions", 0, torch.tensor([5.0])),
     "env_replay[0].actions[0] should be an action of Box(-2.0, 2.0, (1,), float32), not a float32 tensor"),
    ("raw_obs-shape", "CartPole-v1", setting("raw_obs", torch.zeros(3, 4)),
     "raw_obs should be a tensor of shape (2, 4), not a float32 tensor of shape (3, 4)"),
    ("obs-nan", "CartPole-v1", filling("obs", math.nan),
     "obs should be a finite float32 tensor of shape (environments, observation size), not a float32 tensor of "
     "shape (2, 4) holding nan"),
    ("obs-observation-size", "Pendulum-v1", observations_of_size(4),
     "obs should be of shape (2, 3) (num_envs 2, and Pendulum-v1's 3 observation values), not a float32 tensor "
     "of shape (2, 4)"),
    ("global_step-string", "CartPole-v1", setting("global_step", "64"),
     "global_step should be a non-negative integer, not '64'"),
    ("global_step-negative", "CartPole-v1", setting("global_step", -5),
     "global_step should be a non-negative integer, not -5"),
    ("global_step-not-iterations", "CartPole-v1", setting("global_step", 50),
     "global_step should be iteration x batch size = 2 x 32 = 64, not 50"),
    ("iteration-negative", "CartPole-v1", setting("iteration", -1),
     "iteration should be a non-negative integer, not -1"),
    ("elapsed_s-nan", "CartPole-v1", setting("elapsed_s", math.nan),
     "elapsed_s should be a non-negative finite number of seconds, not nan"),
    ("model-nan", "CartPole-v1", filling("model", "actor.0.weight", math.nan),
     "model['actor.0.weight'] should be a finite tensor, not a float32 tensor of shape (64, 4) holding nan"),
    ("model-not-a-tensor", "CartPole-v1", setting("model", "actor.0.bias", [0.0] * 64),
     "model['actor.0.bias'] should be a finite tensor, not a list of 64 items"),
    ("optimizer-inf", "CartPole-v1", filling("optimizer", "state", 0, "exp_avg_sq", math.inf),
     "optimizer.state[0]['exp_avg_sq'] should be a finite float tensor, not a float32 tensor of shape (64, 4) "
     "holding inf"),
    ("optimizer-betas", "CartPole-v1", setting("optimizer", "param_groups", 0, "betas", "x"),
     "optimizer.param_groups[0]['betas'] should be two numbers in [0, 1), not 'x'"),
    ("optimizer-step-negative", "CartPole-v1", setting("optimizer", "state", 0, "step", torch.tensor(-4.0)),
     "optimizer.state[0]['step'] should be a finite non-negative float tensor of shape (), not a float32 tensor of "
     "shape () holding negative values"),
    ("resumes-type", "CartPole-v1", setting("resumes", "x"),
     "resumes should be a list of the steps each later session resumed from, not 'x'"),
    ("resumes-beyond-global_step", "CartPole-v1", setting("resumes", [32, 640]),
     "resumes[1] should be an integer from 32 to global_step (64), not 640"),
    ("config-type", "CartPole-v1", setting("config", "x"),
     "config should be a dict of the settings it was trained with, not 'x'"),
]


def refusal(reader: str, run: Path, out: Path, capsys) -> tuple[int, list[str], str]:
    """``(exit status, stderr lines, prog)`` of the command line ``reader`` on ``run``."""
    if reader == "resume":
        status, prog = run_cli(["--resume", run, "--total-timesteps", 96]), "python -m node_rl.ppo"
    elif reader == "evaluate":
        status, prog = evaluate_main([str(run), "--episodes", "1"]), "python -m node_rl.evaluate"
    else:
        status, prog = compare_main(["--runs", str(run), "--out", str(out)]), "python -m node_rl.compare"
    return status, stderr_lines(capsys.readouterr().err), prog


@pytest.mark.parametrize("reader", READERS)
@pytest.mark.parametrize("env_id, change, message", [case[1:] for case in CASES], ids=[case[0] for case in CASES])
def test_a_bad_field_is_one_line_naming_it_and_changes_nothing(trained, tmp_path, capsys, reader, env_id, change,
                                                               message):
    run = crafted(trained, tmp_path, env_id, change)
    before = bytes_of(run)
    out = tmp_path / "OUT"
    expected = f"{run}/checkpoint.pt: {message}"
    if reader == "load_policy":
        with pytest.raises(ValueError) as refused:
            node_rl.load_policy(str(run))
        assert "\n" not in str(refused.value) and expected in str(refused.value), str(refused.value)
    else:
        status, lines, prog = refusal(reader, run, out, capsys)
        assert status == 2, lines
        if reader == "compare":  # the folder is skipped with the reason, then nothing is left to tabulate
            assert len(lines) == 2 and lines[0].startswith(f"{prog}: warning: skipped {run}: "), lines
            assert expected in lines[0] and lines[1].startswith(f"{prog}: error: none of the 1 run folders"), lines
        else:
            assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: ") and expected in lines[0], lines
    assert bytes_of(run) == before  # provenance, config, summary, events, .lock: untouched
    assert not out.exists()


@pytest.mark.parametrize("change, message", [
    (setting("reward_scaler", "x"), "reward_scaler should be a dict with stats and discounted_return, not 'x'"),
    (setting("reward_scaler", "discounted_return", torch.zeros(5, dtype=torch.float64)),
     "reward_scaler.discounted_return should be a finite float tensor of shape (2,), not a float64 tensor of shape "
     "(5,)"),
    (setting("reward_scaler", "stats", "var", -1.0),
     "reward_scaler.stats.var should be a non-negative finite number, not -1.0"),
], ids=["x", "discounted_return-length", "var-negative"])
def test_a_bad_reward_scaler_refuses_the_resume_and_only_the_policy_values_in_env_units(trained, tmp_path, capsys,
                                                                                         change, message):
    """A policy does not need the reward scaler but for ``value(obs, units="env")``, which alone refuses it (the
    contract of docs/ppo.md); a resume needs it and refuses, changing nothing."""
    run = crafted(trained, tmp_path, "CartPole-v1", change)
    before = bytes_of(run)
    assert run_cli(["--resume", run, "--total-timesteps", 96]) == 2
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1 and f"error: {run}/checkpoint.pt: {message}" in lines[0], lines
    assert bytes_of(run) == before
    policy = node_rl.load_policy(str(run))
    with pytest.raises(ValueError, match=r"holds no usable reward-scaling statistics \((.*)\)") as refused:
        policy.value([0.0, 0.0, 0.0, 0.0], units="env")
    assert message in str(refused.value)
    assert evaluate_main([str(run), "--episodes", "1"]) == 0
