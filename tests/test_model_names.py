"""One name per model: the trainer's default run folder names the model as compare does (``ppo``,
``node-<solver>``), and compare's refusal of ``mlp`` says what the baseline is called."""

import re

import pytest

from node_rl.ppo.model_names import model_of, model_settings
from node_rl.ppo import BadRequest
from node_rl.ppo.config import PPOConfig
from node_rl.ppo.run_folder import default_run_dir

TIME = r"\d{8}-\d{6}"


@pytest.mark.parametrize("policy, solver, model", [
    ("mlp", "rk4", "ppo"),
    ("node", "rk4", "node-rk4"),
    ("node", "torchode:tsit5", "node-torchode-tsit5"),  # a valid folder name everywhere
])
def test_the_default_run_folder_names_the_model_as_compare_does(policy, solver, model):
    config = PPOConfig(env_id="CartPole-v1", policy=policy, solver=solver, seed=3)
    folder = default_run_dir(config)
    assert folder.parent.name == "runs"
    assert re.fullmatch(rf"CartPole-v1__{re.escape(model)}__3__{TIME}", folder.name), folder.name
    # ... and compare reads the same model back from the run's config and trains it from the name.
    assert model_of({"policy": policy, "solver": solver}).replace(":", "-") == model
    assert model_settings(model_of({"policy": policy, "solver": solver}))["policy"] == policy


def test_compare_refuses_mlp_naming_the_baseline():
    with pytest.raises(BadRequest, match="the MLP baseline is called 'ppo' here"):
        model_settings("mlp")
