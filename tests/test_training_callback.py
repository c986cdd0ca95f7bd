"""``train(config, callback=...)``: a ``TrainingCallback`` sees the open session before the first update and
after each update, and the session changes only through what it exposes."""

import json

import pytest

from node_rl.ppo import PPOConfig, TrainingCallback, train
from ppo_helpers import TINY_CONFIG


class Recorder(TrainingCallback):
    def __init__(self):
        self.events = []

    def on_training_start(self, session):
        assert session.writer is not None and session.iteration == 0  # open: the log is there, nothing trained
        self.events.append(("start", session.iteration, session.global_step))

    def on_update(self, session):
        self.events.append(("update", session.iteration, session.global_step, session.learning_rate))


def test_a_callback_sees_the_start_and_every_update_with_the_annealed_learning_rate(tmp_path):
    config = PPOConfig(env_id="CartPole-v1", policy="mlp", total_timesteps=128, run_dir=str(tmp_path / "run"),
                       learning_rate=1e-3, **TINY_CONFIG)
    recorder = Recorder()
    summary = train(config, callback=recorder)
    per_update = config.num_envs * config.num_steps
    iterations = summary["iterations"]
    assert iterations == 128 // per_update
    assert recorder.events[0] == ("start", 0, 0)
    updates = recorder.events[1:]
    assert [event[1:3] for event in updates] == [(i, i * per_update) for i in range(1, iterations + 1)]
    # anneal_lr: update i (counted from 0) trains at (1 - i / iterations) of the rate
    assert [event[3] for event in updates] == pytest.approx([1e-3 * (1 - i / iterations) for i in range(iterations)])


def test_a_callback_that_raises_fails_the_run_with_its_reason_and_keeps_the_summary(tmp_path):
    class Broken(TrainingCallback):
        def on_update(self, session):
            raise RuntimeError("the callback broke")

    config = PPOConfig(env_id="CartPole-v1", policy="mlp", total_timesteps=128, run_dir=str(tmp_path / "run"),
                       **TINY_CONFIG)
    with pytest.raises(RuntimeError, match="the callback broke"):
        train(config, callback=Broken())
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["status"] == "failed" and "the callback broke" in summary["reason"]
