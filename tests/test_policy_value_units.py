"""Policy.value's units (issue 30, item 3): the critic's own (rewards scaled by the running std of the
discounted return) by default, the environment's reward units with ``units="env"``."""

import math

import numpy as np
import pytest

import node_rl
from node_rl.ppo.checkpoint import load_checkpoint, save_checkpoint

from ppo_helpers import TINY, run_cli


def train(run_dir, *flags):
    assert run_cli(["--env-id", "Pendulum-v1", "--policy", "mlp", *TINY, "--total-timesteps", 64,
                    *flags, "--run-dir", run_dir]) == 0
    return run_dir


@pytest.fixture(scope="module")
def scaled_run(tmp_path_factory):
    return train(tmp_path_factory.mktemp("value-units") / "scaled", "--normalize-reward")


OBSERVATIONS = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 1.0], [0.0, 1.0, -2.0]])


def saved_std(run_dir) -> float:
    var = load_checkpoint(run_dir / "checkpoint.pt")["reward_scaler"]["stats"]["var"]
    return math.sqrt(float(var) + 1e-8)  # RewardScaler's divisor: sqrt(var + eps), eps 1e-8


def test_env_units_are_the_training_value_times_the_saved_std(scaled_run):
    policy = node_rl.load_policy(str(scaled_run))
    std = saved_std(scaled_run)
    assert std > 1.0  # Pendulum's discounted returns spread far more than one unit: the units differ
    training = policy.value(OBSERVATIONS)
    np.testing.assert_array_equal(policy.value(OBSERVATIONS, units="training"), training)
    np.testing.assert_allclose(policy.value(OBSERVATIONS, units="env"), training * std, rtol=1e-12)
    assert policy.value(OBSERVATIONS[0], units="env") == pytest.approx(training[0] * std, rel=1e-12)


def test_a_run_without_reward_scaling_has_one_unit(tmp_path):
    run_dir = train(tmp_path / "unscaled", "--no-normalize-reward")
    policy = node_rl.load_policy(str(run_dir))
    np.testing.assert_array_equal(policy.value(OBSERVATIONS, units="env"), policy.value(OBSERVATIONS))


def test_missing_statistics_refuse_the_env_units_only(scaled_run, tmp_path):
    state = load_checkpoint(scaled_run / "checkpoint.pt")
    del state["reward_scaler"]["stats"]
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "config.json").write_text((scaled_run / "config.json").read_text())
    save_checkpoint(damaged / "checkpoint.pt", state)
    policy = node_rl.load_policy(str(damaged))
    assert np.all(np.isfinite(policy.value(OBSERVATIONS)))  # training units need no statistics
    with pytest.raises(ValueError, match=r"checkpoint.pt holds no usable reward-scaling statistics .*"
                                         r"value\(obs\) gives it in training units"):
        policy.value(OBSERVATIONS, units="env")


def test_other_units_are_refused(scaled_run):
    policy = node_rl.load_policy(str(scaled_run))
    with pytest.raises(ValueError, match=r"units must be one of 'training', 'env'; got 'raw'"):
        policy.value(OBSERVATIONS, units="raw")
