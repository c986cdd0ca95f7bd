"""The breakdown of ``python -m node_rl.bench ppo --breakdown`` times every part of a real update, and its
floor the same work."""

import pytest

from node_rl.ppo import PPOConfig
from node_rl.bench.ppo_breakdown import PARTS, floor, trainer_breakdown

TINY = dict(env_id="CartPole-v1", num_envs=2, num_steps=32, num_minibatches=2, update_epochs=2,
            total_timesteps=2 * 64, progress=False, torch_threads=1, checkpoint_every=1)


@pytest.mark.parametrize("policy", ["mlp", "node"])
def test_every_part_of_an_update_is_timed_and_the_parts_add_up(policy):
    parts = trainer_breakdown(PPOConfig(policy=policy, solver="rk4", **TINY), updates=2)
    assert set(parts) == {*PARTS, "total"}
    # Each wrapper reached the call it times: a part that was never called would read 0.
    for part in PARTS:
        if part != "trainer, the rest":  # the remainder, checked below
            assert parts[part] > 0, part
    assert sum(parts[part] for part in PARTS) == pytest.approx(parts["total"])
    assert parts["trainer, the rest"] > -1e-6 * parts["total"]  # the wrapped parts never exceed the whole


def test_floor_times_the_same_work_in_bare_loops():
    bare = floor(PPOConfig(policy="mlp", **TINY), updates=2)
    floor_parts = ("env step alone", "rollout forwards alone", "gradient steps alone")
    assert set(bare) == {*floor_parts, "total", "(env step + forward, interleaved)"}
    assert all(milliseconds > 0 for milliseconds in bare.values())
    assert bare["total"] == pytest.approx(sum(bare[part] for part in floor_parts))
