"""docs/results/paper_budget_early_updates.py, the grid's first 1M steps of updates beside a 1M run's: its
learning-rate schedule against what a committed 1M run logged, and its table on made-up runs whose window means
are known in closed form."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "docs" / "results" / "paper_budget_early_updates.py"
BATCH = 2_048  # the mujoco preset's one env x 2,048 steps


@pytest.fixture(scope="module")
def early_updates():
    spec = importlib.util.spec_from_file_location("paper_budget_early_updates", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_learning_rate_schedule_is_the_one_a_committed_1m_run_logged(early_updates):
    folder = REPO / "results" / "table1" / "HalfCheetah-v5" / "ppo" / "seed-1"
    config = json.loads((folder / "config.json").read_text())
    steps, logged = early_updates.events_of(folder, ("charts/learning_rate",))["charts/learning_rate"]
    assert len(steps) == config["total_timesteps"] // BATCH  # every update's
    np.testing.assert_allclose(early_updates.learning_rates(config, steps), logged, rtol=1e-6)  # logged as float32


def _config(budget: int) -> dict:
    return {"num_envs": 1, "num_steps": BATCH, "learning_rate": 3e-4, "anneal_lr": True, "total_timesteps": budget}


def _updates(budget: int, until: int) -> np.ndarray:
    """Steps of a run's updates up to ``until``; its approx_kl is the step in millions, its entropy minus that."""
    return np.arange(BATCH, min(budget, until) + 1, BATCH, dtype=np.float64)


def _one_m_run(folder: Path) -> np.ndarray:
    from torch.utils.tensorboard import SummaryWriter
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(_config(1_000_000)))
    steps = _updates(1_000_000, 1_000_000)
    with SummaryWriter(log_dir=str(folder)) as writer:
        for step in steps:
            writer.add_scalar("losses/approx_kl", step / 1e6, int(step))
            writer.add_scalar("losses/entropy", -step / 1e6, int(step))
    return steps


def _grid_run(folder: Path, recorded_until: int) -> np.ndarray:
    """A 15M run whose record/updates chunk stops at ``recorded_until``; its approx_kl is twice the 1M run's."""
    (folder / "record").mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(_config(15_000_000)))
    steps = _updates(15_000_000, recorded_until)
    kl = [float(2 * step / 1e6) for step in steps]
    lines = ["step,approx_kl,clipfrac,entropy"] + [f"{int(s)},{k!r},0.5,{-k!r}" for s, k in zip(steps, kl)]
    (folder / "record" / f"updates-{int(steps[0])}-{int(steps[-1])}.csv").write_text("\n".join(lines) + "\n")
    return steps


def test_each_window_holds_both_runs_means_and_their_learning_rates_ratio(early_updates, tmp_path):
    table1, grid = tmp_path / "table1", tmp_path / "grid"
    for model in early_updates.MODELS:
        one_m_steps = _one_m_run(table1 / "HalfCheetah-v5" / model / "seed-1")
        grid_steps = _grid_run(grid / "HalfCheetah-v5" / model / "seed-1", recorded_until=650_000)
    text = early_updates.comparison("HalfCheetah-v5", 1, 250_000, grid, table1)
    rows = [line for line in text.splitlines() if line.startswith("| ppo |")]
    assert [row.split(" | ")[1] for row in rows] == ["0-0.25M", "0.25-0.5M", "0.5-0.75M", "0.75-1M"]

    def mean(steps, low, high, scale=1.0):
        return float((scale * steps[(steps > low) & (steps <= high)] / 1e6).mean())

    def rate(budget, steps, low, high):  # the update at step (i + 1) x batch trains at (1 - i / updates) x 3e-4
        inside = steps[(steps > low) & (steps <= high)]
        return float(((1 - (inside / BATCH - 1) / (budget // BATCH)) * 3e-4).mean())

    low, high = 250_000, 500_000
    expected = [f"{rate(15_000_000, grid_steps, low, high) / rate(1_000_000, one_m_steps, low, high):.2f}",
                f"{mean(one_m_steps, low, high):.4f}", f"{mean(grid_steps, low, high, 2):.4f}",
                f"{-mean(one_m_steps, low, high):.2f}", f"{-mean(grid_steps, low, high, 2):.2f}"]
    assert rows[1] == "| ppo | 0.25-0.5M | " + " | ".join(expected) + " |"
    # the record's last window is partial (to 650,000): its means are of the updates it holds
    assert rows[2].split(" | ")[4] == f"{mean(grid_steps, 500_000, 750_000, 2):.4f}"
    # past the record, the grid run's cells say so, and the ratio has no grid run to measure
    assert rows[3] == (f"| ppo | 0.75-1M | not recorded | {mean(one_m_steps, 750_000, 1_000_000):.4f} | not recorded"
                       f" | {-mean(one_m_steps, 750_000, 1_000_000):.2f} | not recorded |")


def test_a_missing_run_is_named(early_updates, tmp_path):
    _one_m_run(tmp_path / "table1" / "HalfCheetah-v5" / "ppo" / "seed-1")
    with pytest.raises(SystemExit, match="grid/HalfCheetah-v5/ppo/seed-1"):
        early_updates.comparison("HalfCheetah-v5", 1, 100_000, tmp_path / "grid", tmp_path / "table1")
