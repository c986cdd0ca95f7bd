"""Stable-Baselines3 PPO trains with the LatentODEBlock features extractor."""

import subprocess
import sys

import pytest
import torch

stable_baselines3 = pytest.importorskip("stable_baselines3", reason="the sb3 extra is not installed")

from node_rl.adapters.sb3 import LatentODEExtractor  # noqa: E402


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
def test_sb3_ppo_trains_with_the_extractor(env_id):
    torch.manual_seed(0)
    model = stable_baselines3.PPO(
        "MlpPolicy", env_id, n_steps=512, batch_size=128, n_epochs=2, seed=0, device="cpu",
        policy_kwargs=dict(features_extractor_class=LatentODEExtractor,
                           features_extractor_kwargs=dict(method="rk4", latent_dim=8, hidden=32, features_dim=32)))
    extractor = model.policy.features_extractor
    assert isinstance(extractor, LatentODEExtractor)
    before = [p.detach().clone() for p in extractor.parameters()]
    model.learn(total_timesteps=2048)
    assert model.num_timesteps >= 2048
    changed = [not torch.equal(a, b.detach()) for a, b in zip(before, extractor.parameters())]
    assert all(changed), "every parameter of the ODE extractor was trained"
    assert extractor.block.nfe == 16


def test_importing_the_adapter_without_sb3_says_how_to_install_it():
    # Run in a fresh interpreter where stable_baselines3 cannot be imported.
    code = ("import sys; sys.modules['stable_baselines3'] = None\n"
            "try:\n    import node_rl.adapters.sb3\nexcept ImportError as e:\n    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "pip install 'node-rl[sb3]'" in out
