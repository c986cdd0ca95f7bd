"""Two loose ends of the hardening work (issue 25): compare --runs counts a copied run once, and a
loaded policy samples from random numbers of its own, not the caller's."""

import json
import shutil

import numpy as np
import pytest
import torch

import node_rl
from node_rl.compare.__main__ import main as compare_main

from ppo_helpers import TINY, run_cli, stderr_lines


@pytest.fixture(scope="module")
def two_seeds(tmp_path_factory):
    root = tmp_path_factory.mktemp("copies")
    for seed in (1, 2):
        assert run_cli(["--env-id", "CartPole-v1", "--policy", "mlp", "--seed", seed, *TINY, "--total-timesteps", 64,
                        "--run-dir", root / "grid" / f"seed-{seed}"]) == 0
    return root / "grid"


def seeds_in_table(out) -> str:
    return (out / "table.md").read_text().splitlines()[2].split(" | ")[2]  # the Seeds cell of the ppo row


def test_a_copied_run_counts_once_with_a_warning_naming_both(two_seeds, tmp_path, capsys):
    copy = tmp_path / "backup" / "seed-1"
    shutil.copytree(two_seeds / "seed-1", copy)
    capsys.readouterr()
    assert compare_main(["--runs", str(two_seeds), str(tmp_path / "backup"), "--out", str(tmp_path / "out"),
                         "--no-eval"]) == 0
    assert seeds_in_table(tmp_path / "out") == "2"
    warnings = [line for line in stderr_lines(capsys.readouterr().err) if "copy of the run" in line]
    assert len(warnings) == 1, warnings
    assert str(copy) in warnings[0] and str(two_seeds / "seed-1") in warnings[0], warnings


def test_a_run_of_the_same_seed_with_other_settings_is_refused(two_seeds, tmp_path, capsys):
    other = tmp_path / "other" / "seed-1"
    assert run_cli(["--env-id", "CartPole-v1", "--policy", "mlp", "--seed", 1, *TINY, "--total-timesteps", 64,
                    "--learning-rate", "0.001", "--run-dir", other]) == 0
    capsys.readouterr()
    assert compare_main(["--runs", str(two_seeds), str(tmp_path / "other"), "--out", str(tmp_path / "out"),
                         "--no-eval"]) == 2
    [line] = stderr_lines(capsys.readouterr().err)
    assert "learning_rate" in line and "a row would pool two experiments" in line and str(other) in line, line


def test_runs_that_differ_only_in_how_they_ran_are_copies(two_seeds, tmp_path):
    copy = tmp_path / "elsewhere" / "seed-2"
    shutil.copytree(two_seeds / "seed-2", copy)
    config = json.loads((copy / "config.json").read_text())
    (copy / "config.json").write_text(json.dumps({**config, "torch_threads": 4, "progress": True}))
    assert compare_main(["--runs", str(two_seeds), str(tmp_path / "elsewhere"), "--out", str(tmp_path / "out"),
                         "--no-eval"]) == 0
    assert seeds_in_table(tmp_path / "out") == "2"


def test_sampled_actions_leave_the_callers_rng_alone(two_seeds):
    policy = node_rl.load_policy(two_seeds / "seed-1")
    obs = np.zeros((256, 4))
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    policy.act(obs, deterministic=False)
    assert torch.equal(torch.rand(3), expected)  # the caller's stream goes on as if nothing had drawn


def test_sampled_actions_repeat_with_the_policy_seed(two_seeds):
    obs = np.zeros((256, 4))
    first = node_rl.load_policy(two_seeds / "seed-1", seed=7)
    again = node_rl.load_policy(two_seeds / "seed-1", seed=7)
    other = node_rl.load_policy(two_seeds / "seed-1", seed=8)
    draws = [first.act(obs, deterministic=False) for _ in range(2)]
    assert not np.array_equal(draws[0], draws[1])  # the policy's stream moves on between calls
    assert all(np.array_equal(draw, again.act(obs, deterministic=False)) for draw in draws)
    assert not np.array_equal(draws[0], other.act(obs, deterministic=False))
    first.seed(7)
    assert np.array_equal(first.act(obs, deterministic=False), draws[0])
