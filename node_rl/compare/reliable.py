"""rliable's statistics (Agarwal et al., NeurIPS 2021) on a comparison's scores, as ``Estimate``s.

Scores are matrices of runs x tasks, as rliable takes them; a task here is one environment at
one budget. Every interval is rliable's stratified bootstrap (runs resampled within each task),
95%, percentile method. rliable draws its resamples from NumPy's global generator, whatever
``random_state`` it is given, so each call here seeds that generator with ``SEED`` first and
restores the caller's state after: the same scores always give the same intervals, and anyone
can repeat them by calling rliable after ``np.random.seed(SEED)``.

With three runs per task, rliable's IQM of one task is the plain mean (a 25% trimmed mean of
three values trims none) and its interval still lies within the range of the runs; what rliable
adds at that size is the aggregate over tasks, whose intervals resample every task's runs.
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np

from .stats import CONFIDENCE, Estimate

SEED = 0
# rliable's bootstrap calls the metric once per resample, in Python (a probability of improvement runs a
# Mann-Whitney test per task: about 1 ms). 2,000 resamples is rliable's own default for performance
# profiles, and ample for one task's 3 seeds (which have 10 distinct resamples); the headline aggregates
# over all tasks get 10,000.
RESAMPLES = 2_000
AGGREGATE_RESAMPLES = 10_000


@contextmanager
def _seeded_numpy():
    state = np.random.get_state()
    np.random.seed(SEED)
    try:
        yield
    finally:
        np.random.set_state(state)


def _matrix(scores) -> np.ndarray:
    scores = np.asarray(scores, np.float64)
    return scores[:, None] if scores.ndim == 1 else scores  # one task's runs: a column


def _estimates(scores, func, reps: int = RESAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """rliable's point estimates and (2 x k) intervals of ``func`` (k values) on a runs x tasks matrix, or on a
    tuple of matrices for a function of several."""
    import logging

    from rliable import library
    logging.getLogger("absl").setLevel(logging.WARNING)  # rliable logs a line per call at INFO
    with _seeded_numpy():
        points, intervals = library.get_interval_estimates({"scores": scores}, func, reps=reps,
                                                            confidence_interval_size=CONFIDENCE)
    return np.atleast_1d(points["scores"]), np.asarray(intervals["scores"]).reshape(2, -1)


def _as_estimates(points, intervals, n: int) -> list[Estimate]:
    if n < 2:  # one run: no spread to resample
        return [Estimate(float(p), float("nan"), float("nan"), n) for p in points]
    return [Estimate(float(p), float(low), float(high), n) for p, low, high in zip(points, *intervals)]


def iqm(scores) -> Estimate:
    """The interquartile mean over every run and task, with its interval."""
    from rliable import metrics
    scores = _matrix(scores)
    points, intervals = _estimates(scores, lambda s: np.array([metrics.aggregate_iqm(s)]))
    return _as_estimates(points, intervals, scores.shape[0])[0]


def probability_of_improvement(model_scores, baseline_scores) -> Estimate:
    """P(model > baseline): the chance that a run of the model beats one of the baseline on a task, averaged
    over tasks (ties count a half), with the interval of resampling each side's runs independently."""
    from rliable import metrics
    model_scores, baseline_scores = _matrix(model_scores), _matrix(baseline_scores)
    points, intervals = _estimates((model_scores, baseline_scores),
                                   lambda x, y: np.array([metrics.probability_of_improvement(x, y)]))
    n = min(model_scores.shape[0], baseline_scores.shape[0])
    return _as_estimates(points, intervals, n)[0]


AGGREGATES = ("IQM", "Mean", "Optimality gap")


def aggregates(scores) -> dict[str, Estimate]:
    """IQM, mean and optimality gap (the shortfall below a normalized score of 1) of normalized scores over
    runs and tasks, each with its interval."""
    from rliable import metrics
    scores = _matrix(scores)
    func = lambda s: np.array([metrics.aggregate_iqm(s), metrics.aggregate_mean(s),
                               metrics.aggregate_optimality_gap(s)])
    points, intervals = _estimates(scores, func, reps=AGGREGATE_RESAMPLES)
    return dict(zip(AGGREGATES, _as_estimates(points, intervals, scores.shape[0])))


def performance_profile(scores, thresholds) -> tuple[np.ndarray, np.ndarray]:
    """The fraction of runs (over all tasks) whose normalized score is above each threshold, and its (2 x k)
    interval."""
    from rliable import library
    with _seeded_numpy():
        profiles, intervals = library.create_performance_profile({"scores": _matrix(scores)}, thresholds,
                                                                 reps=RESAMPLES,
                                                                 confidence_interval_size=CONFIDENCE)
    return np.asarray(profiles["scores"]), np.asarray(intervals["scores"])


def iqm_curve(score_points) -> tuple[np.ndarray, np.ndarray]:
    """The IQM at each point of training, and its (2 x k) interval: ``score_points`` is runs x tasks x points.

    Each point's IQM is rliable's ``aggregate_iqm`` (a 25% trimmed mean over all runs and tasks), computed for
    every point in one call: rliable's example loops over the points, 20 calls per resample here."""
    from scipy.stats import trim_mean
    score_points = np.asarray(score_points, np.float64)
    func = lambda s: trim_mean(s.reshape(-1, s.shape[-1]), proportiontocut=0.25, axis=0)
    return _estimates(score_points, func)
