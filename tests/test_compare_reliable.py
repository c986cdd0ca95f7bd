"""compare's rliable statistics on a tiny Acrobot grid (ppo and node-rk4, 3 seeds each), checked against
rliable called directly on the runs' own final returns (the same point estimates; intervals of compare's
vectorized bootstrap within Monte Carlo error of rliable's own), and against normalizations computed here
from the runs' summaries and the cached random-policy return."""

import csv
import json
import shutil

import numpy as np
import pytest
from rliable import library, metrics

from node_rl.compare.__main__ import main
from node_rl.compare.curves import returns_through_training
from node_rl.compare.random_policy import CACHE, cache_key, measure
from node_rl.compare.reliable import SEED

MODELS, SEEDS, STEPS = ("ppo", "node-rk4"), (1, 2, 3), 16384  # 16 updates of 1024 steps: Acrobot starts to learn
ENV = "Acrobot-v1"


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("reliable-grid")
    assert main(["--env-id", ENV, "--models", *MODELS, "--seeds", *map(str, SEEDS), "--total-timesteps", str(STEPS),
                 "--no-progress", "--out", str(out)]) == 0
    return out


def final_returns(out, model) -> np.ndarray:
    """The model's final returns in seed order, read from the runs' summary.json files."""
    return np.array([json.loads((out / ENV / model / f"seed-{s}" / "summary.json").read_text())["final_return"]
                     for s in SEEDS])


def csv_rows(path, key) -> dict:
    with open(path, newline="") as stream:
        return {row[key]: row for row in csv.DictReader(stream)}


def estimate(row, name) -> tuple[float, float, float]:
    return float(row[f"{name}_mean"]), float(row[f"{name}_low"]), float(row[f"{name}_high"])


# rliable's own bootstrap calls the metric once per resample: 5,000 keep these tests to seconds, and its Monte
# Carlo error well inside the tolerance below.
REFERENCE_RESAMPLES = 5_000


def direct(scores, func, reps=REFERENCE_RESAMPLES) -> tuple[float, float, float]:
    """rliable itself: (point, low, high) of a one-value ``func``."""
    np.random.seed(SEED)
    points, intervals = library.get_interval_estimates({"x": scores}, func, reps=reps)
    return float(np.ravel(points["x"])[0]), *map(float, np.ravel(intervals["x"]))


def assert_rliables(got, scores, func):
    """``got`` (point, low, high) is rliable's point on ``scores`` and, within 5% of the scores' range, its
    interval."""
    point, low, high = direct(scores, func)
    values = np.concatenate([np.ravel(s) for s in (scores if isinstance(scores, tuple) else (scores,))])
    tolerance = 0.05 * (values.max() - values.min())
    assert got[0] == pytest.approx(point, rel=1e-12, abs=1e-12)
    assert got[1] == pytest.approx(low, abs=tolerance), (got, low, high)
    assert got[2] == pytest.approx(high, abs=tolerance), (got, low, high)


IQM = lambda s: np.array([metrics.aggregate_iqm(s)])
IMPROVEMENT = lambda x, y: np.array([metrics.probability_of_improvement(x, y)])


def test_each_rows_iqm_and_probability_of_improvement_are_rliables_on_the_runs_returns(grid):
    table = csv_rows(grid / "table.csv", "model")
    for model in MODELS:
        returns = final_returns(grid, model)
        assert not np.isnan(returns).any() and len(set(returns)) > 1  # seeds that differ: intervals with width
        assert_rliables(estimate(table[model], "iqm_final_return"), returns[:, None], IQM)
        assert [float(v) for v in table[model]["final_return_by_seed"].split()] == list(returns)
    assert table["ppo"]["p_improvement_mean"] == ""  # no baseline against itself
    model, baseline = final_returns(grid, "node-rk4")[:, None], final_returns(grid, "ppo")[:, None]
    assert_rliables(estimate(table["node-rk4"], "p_improvement"), (model, baseline), IMPROVEMENT)
    wins = np.mean([(m > b) + 0.5 * (m == b) for m in model[:, 0] for b in baseline[:, 0]])
    assert float(table["node-rk4"]["p_improvement_mean"]) == pytest.approx(wins)  # its definition, by hand


def test_the_markdown_table_shows_each_seeds_return_and_the_rliable_columns(grid):
    text = (grid / "table.md").read_text()
    returns = final_returns(grid, "ppo")
    assert "; ".join(f"{s}: {r:.1f}" for s, r in zip(SEEDS, returns)) in text
    assert "| IQM final return | P(model > ppo) |" in text


def test_the_aggregates_normalize_by_the_cached_random_return_and_the_best_run(grid):
    cached = json.loads((grid / CACHE).read_text())["measurements"]
    assert [{k: e[k] for k in cache_key(ENV, None)} for e in cached] == [cache_key(ENV, None)]
    random_return = cached[0]["mean_return"]
    assert random_return == pytest.approx(np.mean(measure(ENV, None)))  # the cache holds what was measured
    assert -500 <= random_return < -400  # a random policy rarely swings Acrobot up within its 500 steps
    returns = {model: final_returns(grid, model) for model in MODELS}
    best = max(r.max() for r in returns.values())
    normalized = {model: ((r - random_return) / (best - random_return))[:, None] for model, r in returns.items()}
    aggregates = csv_rows(grid / "aggregates.csv", "model")
    for model in MODELS:
        for name, metric in (("IQM", metrics.aggregate_iqm), ("Mean", metrics.aggregate_mean),
                             ("Optimality gap", metrics.aggregate_optimality_gap)):
            one_metric = lambda s, metric=metric: np.array([metric(s)])
            assert_rliables(estimate(aggregates[model], name), normalized[model], one_metric)
    assert_rliables(estimate(aggregates["node-rk4"], "P(model > ppo)"), (normalized["node-rk4"], normalized["ppo"]),
                    IMPROVEMENT)
    assert f"| {ENV} ({STEPS:,} steps) | {random_return:.2f} | {best:.2f} |" in (grid / "aggregates.md").read_text()
    for plot in ("performance_profile.png", "sample_efficiency.png", "nfe.png", "curves.png"):
        assert (grid / plot).stat().st_size > 10_000, plot


def test_the_random_return_is_taken_from_the_cache_while_its_key_matches(grid, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    key = cache_key(ENV, None)
    planted = {"measurements": [{**key, "mean_return": -1000.0, "returns": [-1000.0]}]}
    (out / CACHE).write_text(json.dumps(planted))
    assert main(["--runs", str(grid / ENV), "--out", str(out), "--no-eval"]) == 0
    assert "| -1000.00 |" in (out / "aggregates.md").read_text()
    # Another key (here, a different Gymnasium) is another measurement: the planted value is not used.
    (out / CACHE).write_text(json.dumps({"measurements": [{**key, "gymnasium": "0.0.1", "mean_return": -1000.0}]}))
    assert main(["--runs", str(grid / ENV), "--out", str(out), "--no-eval"]) == 0
    assert "| -1000.00 |" not in (out / "aggregates.md").read_text()
    assert json.loads((out / CACHE).read_text())["measurements"][-1]["gymnasium"] == key["gymnasium"]


def test_nfe_is_the_methods_evaluations_per_forward_pass(grid):
    table = csv_rows(grid / "table.csv", "model")
    assert float(table["node-rk4"]["mean_nfe_mean"]) == 4.0  # one rk4 step: four field evaluations
    assert table["ppo"]["mean_nfe_mean"] == "nan"


def test_the_sample_efficiency_curve_ends_at_each_runs_final_return(grid):
    """The curve is read from the events, the final return from the trainer's episode statistics."""
    for model in MODELS:
        for seed, final_return in zip(SEEDS, final_returns(grid, model)):
            through = returns_through_training(grid / ENV / model / f"seed-{seed}", STEPS)
            assert through[-1] == pytest.approx(final_return, rel=1e-5)


def test_an_extended_run_is_evaluated_again_and_never_pooled_with_the_shorter_runs(grid, tmp_path):
    out = tmp_path / "grid"
    shutil.copytree(grid, out)
    folder = out / ENV / "ppo" / "seed-1"
    evaluation = json.loads((folder / "evaluation.json").read_text())
    assert evaluation["steps"] == STEPS
    assert main(["--env-id", ENV, "--models", "ppo", "--seeds", "1", "--total-timesteps", str(2 * STEPS),
                 "--no-progress", "--out", str(out)]) == 0
    assert json.loads((folder / "evaluation.json").read_text())["steps"] == 2 * STEPS
    assert main(["--runs", str(out / ENV), "--out", str(out)]) == 0
    with open(out / "table.csv", newline="") as stream:
        table_rows = [(r["model"], r["steps"], r["seeds"]) for r in csv.DictReader(stream)]
    assert table_rows == [("ppo", str(STEPS), "2 3"), ("node-rk4", str(STEPS), "1 2 3"), ("ppo", str(2 * STEPS), "1")]
    assert (f"Split: {ENV} ppo: runs of 2 budgets ({STEPS:,}, {2 * STEPS:,} steps) are a row each"
            in (out / "table.md").read_text())
    text = (out / "aggregates.md").read_text()
    # Two tasks now; neither model has the same number of runs on both, so neither can be aggregated.
    assert "Not aggregated: ppo: 2 runs on" in text and "Not aggregated: node-rk4: no runs on" in text


# -- several tasks, without training: records made here ---------------------------------------------

def record(env_id, model, seed, final_return, steps=1000):
    from node_rl.compare import RunRecord
    return RunRecord(path=None, env_id=env_id, model=model, seed=seed, steps=steps, final_return=final_return,
                     final_ep_len=1.0, elapsed_s=1.0, eval_return=float("nan"))


# Five seeds on two tasks, with outliers, so the IQM (which trims 2 of each end of the 10 scores) and the mean
# differ, and each task's best is its own.
RETURNS = {("CartPole-v1", "ppo"): [100, 150, 480, 120, 90], ("CartPole-v1", "node-rk4"): [200, 20, 500, 210, 190],
           ("Acrobot-v1", "ppo"): [-90, -85, -300, -88, -95], ("Acrobot-v1", "node-rk4"): [-80, -500, -84, -86, -79]}
FLOORS = {"CartPole-v1": 22.0, "Acrobot-v1": -498.0}


def planted_floors(out):
    """random_policy.json holding FLOORS, so that nothing is measured."""
    out.mkdir(exist_ok=True)
    entries = [{**cache_key(env_id, None), "mean_return": floor} for env_id, floor in FLOORS.items()]
    (out / CACHE).write_text(json.dumps({"measurements": entries}))


def test_aggregates_over_several_tasks_are_rliables_on_matrices_normalized_here(tmp_path):
    from node_rl.compare.aggregates import score_matrices, summaries, tasks
    planted_floors(tmp_path)
    records = [record(env, model, seed, float(r)) for (env, model), values in RETURNS.items()
               for seed, r in enumerate(values, start=1)]
    task_list, problems = tasks(records, tmp_path)
    assert [t.env_id for t in task_list] == ["CartPole-v1", "Acrobot-v1"] and problems == []
    matrices, left_out = score_matrices(records, task_list)
    assert left_out == []
    expected = {}
    for model in ("ppo", "node-rk4"):
        columns = []
        for env in ("CartPole-v1", "Acrobot-v1"):
            best = max(max(RETURNS[env, m]) for m in ("ppo", "node-rk4"))
            columns.append((np.array(RETURNS[env, model]) - FLOORS[env]) / (best - FLOORS[env]))
        expected[model] = np.stack(columns, axis=1)
        np.testing.assert_allclose(matrices[model], expected[model], rtol=0, atol=1e-15)
    result = summaries(matrices)
    for model in ("ppo", "node-rk4"):
        assert result[model]["IQM"].mean != pytest.approx(result[model]["Mean"].mean)  # the trim matters here
        for name, metric in (("IQM", metrics.aggregate_iqm), ("Mean", metrics.aggregate_mean),
                             ("Optimality gap", metrics.aggregate_optimality_gap)):
            one_metric = lambda s, metric=metric: np.array([metric(s)])
            got = result[model][name]
            assert_rliables((got.mean, got.low, got.high), matrices[model], one_metric)
    got = result["node-rk4"]["P(model > ppo)"]
    assert_rliables((got.mean, got.low, got.high), (matrices["node-rk4"], matrices["ppo"]), IMPROVEMENT)


def test_a_task_no_run_beats_the_random_policy_on_is_left_out_alone(tmp_path):
    from node_rl.compare.aggregates import tasks
    planted_floors(tmp_path)
    records = [record("CartPole-v1", "ppo", 1, 10.0), record("CartPole-v1", "ppo", 2, 21.0),
               record("Acrobot-v1", "ppo", 1, -90.0)]
    task_list, problems = tasks(records, tmp_path)
    assert [t.env_id for t in task_list] == ["Acrobot-v1"]
    assert problems == ["CartPole-v1 (1,000 steps): the best final return (21.00) is not above the random "
                        "policy's (22.00)"]


def test_the_statistics_leave_the_callers_numpy_generator_where_it_was():
    from node_rl.compare import reliable
    np.random.seed(5)
    expected = np.random.rand(3)
    np.random.seed(5)
    reliable.iqm([1.0, 2.0, 4.0])
    reliable.probability_of_improvement([1.0, 2.0], [1.5, 0.5])
    assert np.array_equal(np.random.rand(3), expected)


def test_a_cached_floor_that_is_not_a_finite_number_is_measured_again(tmp_path):
    from node_rl.compare.random_policy import random_return
    (tmp_path / CACHE).write_text('{"measurements": [%s]}' % json.dumps(
        {**cache_key("CartPole-v1", None), "mean_return": 0}).replace('"mean_return": 0', '"mean_return": NaN'))
    value = random_return("CartPole-v1", None, tmp_path)
    assert value == pytest.approx(np.mean(measure("CartPole-v1", None))) and 15 < value < 30


def test_a_task_whose_runs_cut_episodes_differently_is_left_out_alone(tmp_path):
    from dataclasses import replace

    from node_rl.compare.aggregates import tasks
    planted_floors(tmp_path)
    records = [replace(record("CartPole-v1", "ppo", 1, 100.0), max_episode_steps=200),
               record("CartPole-v1", "ppo", 2, 120.0), record("Acrobot-v1", "ppo", 1, -90.0)]
    task_list, problems = tasks(records, tmp_path)
    assert [t.env_id for t in task_list] == ["Acrobot-v1"]
    assert problems == ["CartPole-v1 (1,000 steps): its runs cut episodes at different lengths (max_episode_steps "
                        "200, None); tabulate them separately"]
