"""docs/results/paper_budget_early_updates.py, the grid's first 1M steps of updates beside a 1M run's: its
learning-rate schedule against what a committed 1M run logged, and its table on made-up runs whose window means
are known in closed form."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from docs_scripts import load_script

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "docs" / "results" / "paper_budget_early_updates.py"
BATCH = 2_048  # the mujoco preset's one env x 2,048 steps, as the committed config.json says


@pytest.fixture(scope="module")
def early_updates():
    return load_script(SCRIPT)


def test_the_learning_rate_schedule_is_the_one_a_committed_1m_run_logged(early_updates):
    folder = REPO / "results" / "table1" / "HalfCheetah-v5" / "ppo" / "seed-1"
    run = early_updates.one_m_run(folder)
    steps, logged = early_updates.events_of(folder, ("charts/learning_rate",))["charts/learning_rate"]
    np.testing.assert_array_equal(run.steps, steps)
    assert len(steps) == run.config.num_iterations  # every update's
    np.testing.assert_allclose(run.learning_rates(np.ones(len(steps), bool)), logged, rtol=1e-6)  # logged as float32


def _config(folder: Path, budget: int) -> None:
    """A committed 1M run's config.json, with the budget given."""
    config = json.loads((REPO / "results" / "table1" / "HalfCheetah-v5" / "ppo" / "seed-1" / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**config, "total_timesteps": budget}))


def _updates(budget: int, until: int) -> np.ndarray:
    return np.arange(BATCH, min(budget, until) + 1, BATCH, dtype=np.float64)


def _one_m_run(folder: Path, seed: int) -> np.ndarray:
    """Its approx_kl is the step in millions times the seed, its entropy minus that."""
    from torch.utils.tensorboard import SummaryWriter
    folder.mkdir(parents=True)
    _config(folder, 1_000_000)
    steps = _updates(1_000_000, 1_000_000)
    with SummaryWriter(log_dir=str(folder)) as writer:
        for step in steps:
            writer.add_scalar("losses/approx_kl", seed * step / 1e6, int(step))
            writer.add_scalar("losses/entropy", -seed * step / 1e6, int(step))
    return steps


def _grid_run(folder: Path, recorded_until: int) -> np.ndarray:
    """A 15M run whose record/updates chunk stops at ``recorded_until``; its approx_kl is 1.5 times the step in
    millions (between the 1M runs' seeds 1 and 2), its entropy minus that."""
    (folder / "record").mkdir(parents=True)
    _config(folder, 15_000_000)
    steps = _updates(15_000_000, recorded_until)
    kl = [float(1.5 * step / 1e6) for step in steps]
    lines = ["step,approx_kl,clipfrac,entropy"] + [f"{int(s)},{k!r},0.5,{-k!r}" for s, k in zip(steps, kl)]
    (folder / "record" / f"updates-{int(steps[0])}-{int(steps[-1])}.csv").write_text("\n".join(lines) + "\n")
    return steps


def test_each_window_holds_both_runs_means_the_1m_seeds_range_and_the_learning_rates_ratio(early_updates, tmp_path):
    table1, grid = tmp_path / "table1", tmp_path / "grid"
    for model in early_updates.one_seed.MODELS:
        for seed in (1, 2, 3):
            one_m_steps = _one_m_run(table1 / "HalfCheetah-v5" / model / f"seed-{seed}", seed)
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
    one_m = mean(one_m_steps, low, high)
    expected = [f"{rate(15_000_000, grid_steps, low, high) / rate(1_000_000, one_m_steps, low, high):.2f}",
                f"{one_m:.4f}", f"{mean(grid_steps, low, high, 1.5):.4f}", f"{one_m:.4f} to {3 * one_m:.4f}",
                f"{-one_m:.2f}", f"{-mean(grid_steps, low, high, 1.5):.2f}", f"{-3 * one_m:.2f} to {-one_m:.2f}"]
    assert rows[1] == "| ppo | 0.25-0.5M | " + " | ".join(expected) + " |"
    # the record ends at 650,000, inside the third window: a part is no mean, and neither is what comes after
    for row in rows[2:]:
        cells = row.strip("| ").split(" | ")
        assert [cells[i] for i in (2, 4, 7)] == ["not recorded"] * 3
        assert cells[3] != "not recorded" and cells[5] != "not recorded"  # the 1M runs hold every update


def test_a_missing_run_is_named(early_updates, tmp_path):
    _one_m_run(tmp_path / "table1" / "HalfCheetah-v5" / "ppo" / "seed-1", 1)
    with pytest.raises(SystemExit, match="grid/HalfCheetah-v5/ppo/seed-1"):
        early_updates.comparison("HalfCheetah-v5", 1, 100_000, tmp_path / "grid", tmp_path / "table1")


def test_every_figure_docs_results_quotes_from_it_is_one_it_prints(early_updates):
    """docs/results.md's paragraph on these comparisons (HalfCheetah-v5 seed 1, Humanoid-v5 seed 2) quotes
    figures from the committed runs: each must be one the script prints for them now, not typed or stale."""
    page = (REPO / "docs" / "results.md").read_text()
    paragraph = page[page.index("Do these runs train as the 1M-step runs"):page.index("### Published PPO figures")]
    printed = "".join(early_updates.comparison(env_id, seed, 100_000)
                      for env_id, seed in (("HalfCheetah-v5", 1), ("Humanoid-v5", 2)))
    figures = re.compile(r"-?\d+\.\d+")
    quoted = set(figures.findall(paragraph))
    assert len(quoted) > 30  # the paragraph's figures, the windows' bounds among them
    assert quoted <= set(figures.findall(printed)), sorted(quoted - set(figures.findall(printed)))
