"""``python -m node_rl.compare``: a 2-model x 2-seed grid on Acrobot-v1 at a tiny budget, the table's
columns, and the paper's deltas against values computed by hand from the runs' summary.json."""

import csv
import json

import numpy as np
import pytest

from node_rl.compare.__main__ import main
from node_rl.ppo.model_names import model_settings
from node_rl.compare.stats import bootstrap_mean
from node_rl.compare.table import COLUMNS
from node_rl.ppo import BadRequest

STEPS = 8192  # 8 updates of the classic preset's 1024 steps: each of the 8 envs finishes two 500-step episodes


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    argv = ["--env-id", "Acrobot-v1", "--models", "ppo", "node-rk4", "--seeds", "1", "2",
            "--total-timesteps", str(STEPS), "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    return out


def summaries(out, model):
    return [json.loads((out / "Acrobot-v1" / model / f"seed-{s}" / "summary.json").read_text()) for s in (1, 2)]


def test_the_grid_writes_a_run_per_cell_and_the_outputs(grid):
    for model in ("ppo", "node-rk4"):
        for summary in summaries(grid, model):
            assert summary["status"] == "finished" and summary["total_timesteps"] == STEPS
    for name in ("table.md", "table.csv", "curves.png", "ep_len.png"):
        assert (grid / name).stat().st_size > 0, name
    header = (grid / "table.md").read_text().splitlines()[0]
    assert [cell.strip() for cell in header.strip("|").split("|")] == COLUMNS


def test_deltas_are_the_paper_formulas_on_seed_means(grid):
    ppo, node = summaries(grid, "ppo"), summaries(grid, "node-rk4")
    time_ppo = np.mean([s["elapsed_s"] for s in ppo])
    time_node = np.mean([s["elapsed_s"] for s in node])
    return_ppo = np.mean([s["final_return"] for s in ppo])
    return_node = np.mean([s["final_return"] for s in node])
    with (grid / "table.csv").open() as stream:
        rows = {row["model"]: row for row in csv.DictReader(stream)}
    assert rows["ppo"]["delta_time_mean"] == "" and rows["ppo"]["delta_norm_mean"] == ""
    assert float(rows["node-rk4"]["delta_time_mean"]) == pytest.approx((time_node - time_ppo) / time_ppo, rel=1e-12)
    assert float(rows["node-rk4"]["delta_norm_mean"]) == pytest.approx(
        (return_node - return_ppo) / abs(return_ppo), rel=1e-12)
    assert float(rows["ppo"]["final_return_mean"]) == pytest.approx(return_ppo, rel=1e-12)
    low, high = float(rows["ppo"]["final_return_low"]), float(rows["ppo"]["final_return_high"])
    assert min(s["final_return"] for s in ppo) <= low <= return_ppo <= high <= max(s["final_return"] for s in ppo)
    # Each run was evaluated once, deterministically, and the result cached beside it.
    evaluation = json.loads((grid / "Acrobot-v1" / "ppo" / "seed-1" / "evaluation.json").read_text())
    assert evaluation["deterministic"] and evaluation["episodes"] == 10


def test_a_second_call_reads_finished_runs_instead_of_training(grid, capsys):
    before = (grid / "Acrobot-v1" / "ppo" / "seed-1" / "checkpoint.pt").stat().st_mtime_ns
    assert main(["--runs", str(grid), "--out", str(grid)]) == 0
    assert main(["--env-id", "Acrobot-v1", "--models", "ppo", "--seeds", "1", "--total-timesteps", str(STEPS),
                 "--out", str(grid), "--no-progress"]) == 0
    assert "finished, read from" in capsys.readouterr().err
    assert (grid / "Acrobot-v1" / "ppo" / "seed-1" / "checkpoint.pt").stat().st_mtime_ns == before


def test_bootstrap_interval_brackets_the_mean_and_is_reproducible():
    values = [1.0, 2.0, 4.0, 7.0]
    first, second = bootstrap_mean(values), bootstrap_mean(values)
    assert first == second
    assert min(values) <= first.low < first.mean == 3.5 < first.high <= max(values) and first.n == 4


def test_bad_models_and_folders_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(BadRequest, match="unknown model 'lstm'"):
        model_settings("lstm")
    assert main(["--models", "ppo", "node-rk5", "--out", str(tmp_path)]) == 2
    assert main(["--runs", str(tmp_path / "nothing"), "--out", str(tmp_path)]) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 2 and "node-rk5" in lines[0] and "no such folder" in lines[1], lines
