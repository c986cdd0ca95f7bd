"""docs/results/paper_budget_reading.py, the one-seed reading of the paper-budget grid, on a grid of record chunks
made up here, whose milestone means are known in closed form."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from docs_scripts import load_script

SCRIPT = Path(__file__).resolve().parents[1] / "docs" / "results" / "paper_budget_reading.py"
EPISODE_STEPS = 1_000  # one episode finishes every 1,000 steps


@pytest.fixture(scope="module")
def reading_module():
    return load_script(SCRIPT)


def _run(grid: Path, model: str, last_step: int, status: str, chunk_at: int) -> None:
    """A run whose k-th episode ends at step 1,000 k with return k and length 2 k, in two record chunks."""
    folder = grid / "Humanoid-v5" / model / "seed-1"
    (folder / "record").mkdir(parents=True)
    episodes = np.arange(1, last_step // EPISODE_STEPS + 1)
    for part in (episodes[episodes * EPISODE_STEPS <= chunk_at], episodes[episodes * EPISODE_STEPS > chunk_at]):
        lines = ["step,return,length"] + [f"{k * EPISODE_STEPS},{float(k)!r},{2 * k}" for k in part]
        name = f"episodes-{part[0] * EPISODE_STEPS}-{part[-1] * EPISODE_STEPS}.csv"
        (folder / "record" / name).write_text("\n".join(lines) + "\n")
    (folder / "summary.json").write_text(json.dumps({"status": status, "total_timesteps": last_step}))


def test_milestones_plots_and_the_papers_row(reading_module, tmp_path):
    grid, out = tmp_path / "grid", tmp_path / "plots"
    _run(grid, "ppo", 14_999_000, "finished", chunk_at=4_000_000)
    _run(grid, "node-rk4", 6_000_000, "interrupted", chunk_at=2_500_000)
    text = reading_module.reading("Humanoid-v5", 1, grid, out)

    def mean_of_last_100_by(step):  # episodes k = step/1000 - 99 ... step/1000: their mean is k_last - 49.5
        return step / EPISODE_STEPS - 49.5

    milestones_table = text.split("\n\n")[1]
    rows = {line.split(" | ")[0].strip("| "): line for line in milestones_table.splitlines()}
    ppo_milestones = [f"{mean_of_last_100_by(m):,.0f} / {2 * mean_of_last_100_by(m):,.0f}"
                      for m in (1_000_000, 3_000_000, 5_000_000, 10_000_000)]
    # the finished run has reached 15M: its budget, whole updates short of 15,000,000, ends at 14,999,000
    ppo_milestones.append(f"{mean_of_last_100_by(14_999_000):,.0f} / {2 * mean_of_last_100_by(14_999_000):,.0f}")
    assert rows["ppo"] == "| ppo | 14,999,000 | " + " | ".join(ppo_milestones) + " |"
    node_milestones = [f"{mean_of_last_100_by(m):,.0f} / {2 * mean_of_last_100_by(m):,.0f}"
                       for m in (1_000_000, 3_000_000, 5_000_000)] + ["not reached", "not reached"]
    assert rows["node-rk4"] == "| node-rk4 | 6,000,000 | " + " | ".join(node_milestones) + " |"
    paper_rows = [line for line in text.splitlines() if "| 15,001,600 |" in line]
    assert paper_rows == [f"| ppo | 14,999,000 | {mean_of_last_100_by(14_999_000):,.1f} | "
                          f"{2 * mean_of_last_100_by(14_999_000):,.1f} | 15,001,600 | 530.2 | 104.1 |",
                          f"| node-rk4 | 6,000,000 | {mean_of_last_100_by(6_000_000):,.1f} | "
                          f"{2 * mean_of_last_100_by(6_000_000):,.1f} | 15,001,600 | 3,468.8 | 617.4 |"]
    for name in ("Humanoid-v5-seed1-return.png", "Humanoid-v5-seed1-ep_len.png"):
        assert (out / name).read_bytes().startswith(b"\x89PNG")
        assert f"plots/{name}" in text


@pytest.mark.parametrize("node_run", ["not started", "no chunk yet"])
def test_a_model_without_a_record_is_named_and_nothing_is_drawn(reading_module, tmp_path, node_run):
    grid, out = tmp_path / "grid", tmp_path / "plots"
    _run(grid, "ppo", 5_000_000, "interrupted", chunk_at=2_000_000)
    if node_run == "no chunk yet":  # started this session: a summary, but its episodes are only in its events
        folder = grid / "Humanoid-v5" / "node-rk4" / "seed-1"
        folder.mkdir(parents=True)
        (folder / "summary.json").write_text(json.dumps({"status": "interrupted", "total_timesteps": 307_200}))
    with pytest.raises(reading_module.NothingToRead, match=r"no committed episode record for node-rk4 \("):
        reading_module.reading("Humanoid-v5", 1, grid, out)
    assert not out.exists()


def test_a_finished_run_whose_record_stops_short_reaches_only_the_milestones_it_holds(reading_module, tmp_path):
    """summary.json says finished (the lanes write it as they train), but the committed record stops at 6M: the
    reading shows 10M and 15M as not reached rather than the 6M figures under them."""
    grid, out = tmp_path / "grid", tmp_path / "plots"
    _run(grid, "ppo", 6_000_000, "finished", chunk_at=2_000_000)
    _run(grid, "node-rk4", 6_000_000, "interrupted", chunk_at=2_000_000)
    summary = grid / "Humanoid-v5" / "ppo" / "seed-1" / "summary.json"
    summary.write_text(json.dumps({"status": "finished", "total_timesteps": 14_999_000}))
    text = reading_module.reading("Humanoid-v5", 1, grid, out)
    ppo_row = next(line for line in text.splitlines() if line.startswith("| ppo | 6,000,000 |"))
    assert ppo_row.endswith("| not reached | not reached |")


def _updates(grid: Path, model: str, first: int, last: int) -> None:
    """An updates chunk, an update every 1,000 steps from ``first`` to ``last``: approx_kl step / 1,000, clipfrac
    0.25 and entropy -step / 1,000 (an interval's mean moves by 0.5 when its first or last update is wrong)."""
    steps = range(first, last + 1, EPISODE_STEPS)
    lines = ["step,approx_kl,clipfrac,entropy"] + [f"{s},{s / 1e3!r},0.25,{-s / 1e3!r}" for s in steps]
    (grid / "Humanoid-v5" / model / "seed-1" / "record" / f"updates-{first}-{last}.csv").write_text(
        "\n".join(lines) + "\n")


def test_the_update_diagnostics_are_the_means_between_milestones_where_the_record_holds_them(reading_module,
                                                                                             tmp_path):
    grid, out = tmp_path / "grid", tmp_path / "plots"
    _run(grid, "ppo", 14_999_000, "finished", chunk_at=4_000_000)
    _run(grid, "node-rk4", 6_000_000, "interrupted", chunk_at=2_500_000)
    assert "diagnostic" not in reading_module.reading("Humanoid-v5", 1, grid, out)  # no updates chunks: no table
    _updates(grid, "ppo", 1_000, 6_000_000)
    _updates(grid, "ppo", 6_500_000, 14_999_000)  # a segment's events missing in between
    _updates(grid, "node-rk4", 2_001_000, 6_000_000)  # its events before 2M were not on the recording machine
    text = reading_module.reading("Humanoid-v5", 1, grid, out)
    rows = {tuple(cell.strip() for cell in line.strip("|").split("|")[:2]): line
            for line in text.splitlines() if "| approx_kl |" in line or "| clipfrac |" in line or "| entropy |" in line}

    def mean_step(start, end):  # the updates at start + 1,000, ..., end, in thousands
        return (start + EPISODE_STEPS + end) / 2 / 1e3

    missing, ahead = "not recorded", "not reached"
    held = ((0, 1_000_000), (1_000_000, 3_000_000), (3_000_000, 5_000_000))
    last = f"{mean_step(10_000_000, 14_999_000):.3f}"  # the finished run's last interval ends at its budget
    assert rows["ppo", "approx_kl"] == ("| ppo | approx_kl | " + " | ".join(f"{mean_step(a, b):.3f}" for a, b in held)
                                        + f" | {missing} | {last} |")
    assert rows["ppo", "entropy"] == ("| ppo | entropy | " + " | ".join(f"{-mean_step(a, b):.1f}" for a, b in held)
                                      + f" | {missing} | -{mean_step(10_000_000, 14_999_000):.1f} |")
    assert rows["ppo", "clipfrac"] == f"| ppo | clipfrac | 0.25 | 0.25 | 0.25 | {missing} | 0.25 |"
    assert rows["node-rk4", "approx_kl"] == (f"| node-rk4 | approx_kl | {missing} | {missing} | "
                                             f"{mean_step(3_000_000, 5_000_000):.3f} | {ahead} | {ahead} |")
