"""Shared helpers of the PPO tests: tiny budgets, calling the CLI in-process, reading a run folder."""

from __future__ import annotations

import json
import time
from pathlib import Path

from node_rl.ppo.__main__ import main

PAPER_ENVS = ["Acrobot-v1", "LunarLander-v3", "HalfCheetah-v5", "Ant-v5", "Humanoid-v5", "HumanoidStandup-v5"]

# Two updates of a 32-step batch: every run stays well under a second.
TINY = ["--num-envs", "2", "--num-steps", "16", "--num-minibatches", "2", "--update-epochs", "1",
        "--no-progress"]
TINY_CONFIG = dict(num_envs=2, num_steps=16, num_minibatches=2, update_epochs=1, progress=False)


def train_tiny_run(run_dir, steps: int = 64, env_id: str = "CartPole-v1", policy: str = "mlp"):
    """A finished run of ``steps`` steps in ``run_dir`` (32-step updates), made through the command line."""
    assert run_cli(["--env-id", env_id, "--policy", policy, *TINY, "--total-timesteps", steps,
                    "--run-dir", run_dir]) == 0
    return run_dir


def run_cli(argv) -> int:
    """``main(argv)``'s exit status, whether it returns it or raises SystemExit."""
    try:
        return main([str(a) for a in argv])
    except SystemExit as stop:
        return stop.code


def stderr_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


def read_summary(run_dir) -> dict:
    return json.loads((Path(run_dir) / "summary.json").read_text())


def event_files(run_dir) -> list[Path]:
    return sorted(Path(run_dir).glob("events.out.tfevents.*"))


def wait_until_training(process, run_dir, timeout_s: float = 60.0) -> None:
    """Returns once a ``python -m node_rl.ppo`` subprocess has started its events file and trained a while."""
    deadline = time.monotonic() + timeout_s
    while not event_files(run_dir):
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, f"no events file after {timeout_s:.0f} s"
        time.sleep(0.1)
    time.sleep(2.0)  # into the training loop


def read_scalars(run_dir) -> dict[str, list]:
    """``{tag: [ScalarEvent, ...]}`` of every event file in the run folder."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    accumulator = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    accumulator.Reload()
    return {tag: accumulator.Scalars(tag) for tag in accumulator.Tags()["scalars"]}
