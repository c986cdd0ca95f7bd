"""compare's bootstrap: vectorized over resamples, checked against rliable's own (metrics exactly, intervals
within Monte Carlo error), its resamples settable, its results cached against their inputs."""

import json

import numpy as np
import pytest
from rliable import library, metrics

from node_rl.compare import reliable
from node_rl.compare.__main__ import main
from node_rl.compare.stats import bootstrap_mean, resamples, using_resamples

RNG = np.random.default_rng(3)
SCORES = RNG.uniform(0, 1.2, size=(5, 4))  # 5 runs x 4 tasks, continuous: intervals with width
BASELINE = RNG.uniform(0, 1.0, size=(5, 4))
REFERENCE = 5_000  # rliable's bootstrap, a metric call per resample


def rliable_interval(scores, func, reps=REFERENCE):
    np.random.seed(0)
    points, intervals = library.get_interval_estimates({"x": scores}, func, reps=reps)
    return np.ravel(points["x"]), np.asarray(intervals["x"]).reshape(2, -1)


@pytest.mark.parametrize("ours, theirs, args", [
    (lambda s: reliable.aggregates(s)["IQM"], lambda s: np.array([metrics.aggregate_iqm(s)]), (SCORES,)),
    (lambda s: reliable.aggregates(s)["Mean"], lambda s: np.array([metrics.aggregate_mean(s)]), (SCORES,)),
    (lambda s: reliable.aggregates(s)["Optimality gap"], lambda s: np.array([metrics.aggregate_optimality_gap(s)]),
     (SCORES,)),
    (reliable.probability_of_improvement, lambda x, y: np.array([metrics.probability_of_improvement(x, y)]),
     (SCORES, BASELINE)),
])
def test_each_statistic_is_rliables_point_and_interval(ours, theirs, args):
    got = ours(*args)
    points, intervals = rliable_interval(args if len(args) > 1 else args[0], theirs)
    assert got.mean == pytest.approx(points[0], rel=1e-12)
    assert (got.low, got.high) == pytest.approx((intervals[0, 0], intervals[1, 0]), abs=0.01)
    assert got.high - got.low > 0.05  # a real interval, not a point


def test_the_performance_profile_and_the_iqm_curve_are_rliables():
    thresholds = np.linspace(0, 1.2, 13)
    profile, band = reliable.performance_profile(SCORES, thresholds)
    np.random.seed(0)
    theirs, their_band = library.create_performance_profile({"x": SCORES}, thresholds, reps=REFERENCE)
    np.testing.assert_allclose(profile, theirs["x"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(band, their_band["x"], rtol=0, atol=0.051)  # one run of 20 either way at most
    curve_scores = np.stack([SCORES, SCORES * 0.5, SCORES ** 2], axis=-1)  # runs x tasks x 3 points
    points, curve_band = reliable.iqm_curve(curve_scores)
    func = lambda s: np.array([metrics.aggregate_iqm(s[..., k]) for k in range(s.shape[-1])])
    their_points, their_curve_band = rliable_interval(curve_scores, func)
    np.testing.assert_allclose(points, their_points, rtol=1e-12)
    np.testing.assert_allclose(curve_band, their_curve_band, rtol=0, atol=0.01)


def test_the_resamples_are_settable_and_checked():
    assert resamples() == 100_000
    with using_resamples(500):
        assert resamples() == 500
        few = reliable.iqm(SCORES[:, 0])
    assert resamples() == 100_000
    many = reliable.iqm(SCORES[:, 0])
    assert few.mean == many.mean and (few.low, few.high) != (many.low, many.high)
    assert bootstrap_mean([1.0, 2.0, 4.0]) == bootstrap_mean([1.0, 2.0, 4.0])  # seeded: repeatable
    with pytest.raises(ValueError, match="positive integer, got 0"):
        with using_resamples(0):
            pass


def test_results_are_cached_against_their_inputs(tmp_path, monkeypatch):
    calls = []
    real = reliable._resampled
    monkeypatch.setattr(reliable, "_resampled", lambda *a: calls.append(1) or real(*a))
    with reliable.kept_in(tmp_path):
        first = reliable.aggregates(SCORES)
    assert calls and (tmp_path / reliable.CACHE_FILE).is_file()
    calls.clear()
    with reliable.kept_in(tmp_path):
        assert reliable.aggregates(SCORES) == first  # read back exactly
        assert not calls
        changed = SCORES.copy()
        changed[0, 0] += 1e-9
        reliable.aggregates(changed)  # other scores: computed
        assert calls
        calls.clear()
        with using_resamples(1_000):
            reliable.aggregates(SCORES)  # other resamples: computed
        assert calls
    entries = json.loads((tmp_path / reliable.CACHE_FILE).read_text())["entries"]
    assert len(entries) == 3  # the entries this call used; older ones are dropped
    (tmp_path / reliable.CACHE_FILE).write_text("{not json")
    with reliable.kept_in(tmp_path):
        assert reliable.aggregates(SCORES) == first  # an unreadable cache is ignored, and rewritten


def test_compare_takes_the_resamples_from_its_flag(tmp_path, capsys):
    assert main(["--runs", str(tmp_path), "--bootstrap-resamples", "0"]) == 2
    assert "--bootstrap-resamples must be at least 1, got 0" in capsys.readouterr().err
