"""rliable's statistics (Agarwal et al., NeurIPS 2021) on a comparison's scores, as ``Estimate``s.

Scores are matrices of runs x tasks, as rliable takes them; a task here is one environment at
one budget. Every interval is rliable's stratified bootstrap (runs resampled within each task),
95%, percentile method, and every point estimate is rliable's metric by its definition (computed
here, and checked against rliable's own code by the tests; rliable itself is a test dependency only).

The bootstrap is computed here, vectorized over the resamples, rather than by rliable's
``get_interval_estimates``: that calls the metric once per resample in Python (through arch), which
took about 26 of the 29 seconds of ``compare --runs`` on two tiny runs. Here each metric is one NumPy
expression over all resamples at once (the same definitions: rliable's IQM is a 25% trimmed mean over
all runs and tasks, its probability of improvement the Mann-Whitney U over the pairs of runs, ties a
half), so that the resamples can be many and the printed digits stable (``stats.RESAMPLES``).
tests/test_compare_reliable.py checks the points against rliable's metrics and the intervals against
rliable's own bootstrap. The resamples are drawn from ``numpy.random.default_rng(SEED)``: the same
scores always give the same intervals. Results are cached against their inputs (below).

With three runs per task, rliable's IQM of one task is the plain mean (a 25% trimmed mean of
three values trims none) and its interval still lies within the range of the runs; what rliable
adds at that size is the aggregate over tasks, whose intervals resample every task's runs.

The bootstrap's results are cached against their inputs in the output folder (``bootstrap_cache.json``), as
the evaluations are cached beside their runs: ``compare --runs`` over the same finished runs computes each
interval once. An entry's key is a hash of everything its result depends on: the statistic (and
``CACHE_VERSION``, raised when one's definition changes), the scores' exact bits and shape, the number of
resamples and the seed. Any new run, changed return or other ``--bootstrap-resamples`` is another key, so a
stale entry can never be read; entries that the last call did not use are dropped when the cache is written
back. A cache that cannot be read is ignored (and rewritten); one that cannot be written leaves the results
uncached.
"""

from __future__ import annotations

import contextlib
import contextvars
import hashlib
import json
from pathlib import Path
from typing import Optional

import numpy as np

from ..ppo.outcomes import BadRequest
from ..ppo.run_files import read_json_object, write_text
from .stats import CONFIDENCE, Estimate, resamples

SEED = 0
AGGREGATES = ("IQM", "Mean", "Optimality gap")


def _matrix(scores) -> np.ndarray:
    scores = np.asarray(scores, np.float64)
    return scores[:, None] if scores.ndim == 1 else scores  # one task's runs: a column


def _resampled(scores: np.ndarray, reps: int, rng: np.random.Generator) -> np.ndarray:
    """``reps`` stratified resamples of a runs x tasks (x ...) array: each task's runs drawn with replacement
    from that task's own, as rliable's StratifiedBootstrap does. Shape (reps, runs, tasks, ...)."""
    runs, tasks = scores.shape[:2]
    picks = rng.integers(0, runs, size=(reps, runs, tasks))
    return scores[picks, np.arange(tasks)]


def _interval(resampled_values: np.ndarray) -> np.ndarray:
    """The percentile interval (2 x k) of each column of a (reps x k) array of bootstrap estimates."""
    tail = (1 - CONFIDENCE) / 2 * 100
    return np.percentile(resampled_values, [tail, 100 - tail], axis=0)


def _trimmed_mean(values: np.ndarray) -> np.ndarray:
    """rliable's IQM over the last axis: scipy's ``trim_mean(values, 0.25)``, which drops ``int(0.25 n)`` values
    at each end and averages the rest. Written here because importing scipy.stats takes about a second of
    ``compare --runs``, and a partition around the two cuts is cheaper than scipy's sort."""
    n = values.shape[-1]
    low, high = int(0.25 * n), n - int(0.25 * n)
    kept = np.partition(values, (low, high - 1), axis=-1)[..., low:high] if low else values
    return kept.mean(axis=-1)


def _iqm(s: np.ndarray) -> np.ndarray:  # (..., runs, tasks) -> (...)
    return _trimmed_mean(s.reshape(*s.shape[:-2], -1))


def _mean(s: np.ndarray) -> np.ndarray:
    return s.mean(axis=-2).mean(axis=-1)  # rliable's aggregate_mean: per task, then over tasks


def _optimality_gap(s: np.ndarray) -> np.ndarray:
    return 1 - np.minimum(s, 1).reshape(*s.shape[:-2], -1).mean(axis=-1)


def _improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) per task (ties a half: the Mann-Whitney U over n x m pairs), averaged over tasks."""
    greater = x[..., :, None, :] > y[..., None, :, :]
    ties = x[..., :, None, :] == y[..., None, :, :]
    return (greater + 0.5 * ties).mean(axis=(-3, -2)).mean(axis=-1)


# Resamples evaluated at once: bounds the memory of a metric's intermediate arrays (a performance profile
# compares every run with every threshold) whatever the number of resamples.
CHUNK = 5_000


def _estimates(name: str, matrices: tuple, func, reps: Optional[int], key_extra=()) -> tuple[np.ndarray, np.ndarray]:
    """Points (k) and (2 x k) intervals of ``func`` (one or several matrices -> k values), through the cache;
    ``reps`` resamples (default: ``stats.resamples()``); ``key_extra``: other inputs of ``func`` (thresholds),
    part of the cache key."""
    reps = resamples() if reps is None else reps
    if isinstance(reps, bool) or not isinstance(reps, int) or reps < 1:
        raise ValueError(f"the bootstrap's resamples must be a positive integer, got {reps!r}")

    def compute():
        rng = np.random.default_rng(SEED)
        values = []
        for start in range(0, reps, CHUNK):
            count = min(CHUNK, reps - start)
            resamples = [_resampled(m, count, rng) for m in matrices]  # each side on its own, as rliable does
            values.append(np.asarray(func(*resamples)).reshape(count, -1))
        return np.atleast_1d(func(*matrices)), _interval(np.concatenate(values))
    return lookup(name, (*matrices, *key_extra), reps, SEED, compute)


def _as_estimates(points, intervals, n: int) -> list[Estimate]:
    if n < 2:  # one run: no spread to resample
        return [Estimate(float(p), float("nan"), float("nan"), n) for p in points]
    return [Estimate(float(p), float(low), float(high), n) for p, low, high in zip(points, *intervals)]


def iqm(scores, reps: Optional[int] = None) -> Estimate:
    """The interquartile mean over every run and task, with its interval."""
    scores = _matrix(scores)
    points, intervals = _estimates("iqm", (scores,), _iqm, reps)
    return _as_estimates(points, intervals, scores.shape[0])[0]


def probability_of_improvement(model_scores, baseline_scores, reps: Optional[int] = None) -> Estimate:
    """P(model > baseline): the chance that a run of the model beats one of the baseline on a task, averaged
    over tasks (ties count a half), with the interval of resampling each side's runs independently."""
    model_scores, baseline_scores = _matrix(model_scores), _matrix(baseline_scores)
    points, intervals = _estimates("improvement", (model_scores, baseline_scores), _improvement, reps)
    n = min(model_scores.shape[0], baseline_scores.shape[0])
    return _as_estimates(points, intervals, n)[0]


def aggregates(scores, reps: Optional[int] = None) -> dict[str, Estimate]:
    """IQM, mean and optimality gap (the shortfall below a normalized score of 1) of normalized scores over
    runs and tasks, each with its interval."""
    scores = _matrix(scores)
    func = lambda s: np.stack([_iqm(s), _mean(s), _optimality_gap(s)], axis=-1)
    points, intervals = _estimates("aggregates", (scores,), func, reps)
    return dict(zip(AGGREGATES, _as_estimates(points, intervals, scores.shape[0])))


def performance_profile(scores, thresholds, reps: Optional[int] = None) -> tuple[np.ndarray, np.ndarray]:
    """The fraction of runs (over all tasks) whose normalized score is above each threshold, and its (2 x k)
    interval (rliable's score distribution)."""
    thresholds = np.asarray(thresholds, np.float64)
    if np.any(np.diff(thresholds) < 0):
        raise ValueError("a performance profile's thresholds must be in increasing order")
    count = thresholds.size

    def above(s):
        # Counted through each score's rank among the thresholds (one bincount per resample), not by comparing
        # every score with every threshold: a (resamples x runs x thresholds) array would dominate the time.
        flat = s.reshape(*s.shape[:-2], -1)
        ranks = np.where(np.isnan(flat), 0, np.searchsorted(thresholds, flat, side="left"))  # thresholds below
        rows = int(np.prod(flat.shape[:-1]))
        offsets = (np.arange(rows) * (count + 1)).reshape(*flat.shape[:-1], 1)
        per_rank = np.bincount((ranks + offsets).ravel(), minlength=rows * (count + 1))
        at_least = per_rank.reshape(*flat.shape[:-1], count + 1)[..., ::-1].cumsum(axis=-1)[..., ::-1]
        return at_least[..., 1:] / flat.shape[-1]  # above threshold k: a rank of k + 1 or more
    return _estimates("profile", (_matrix(scores),), above, reps, key_extra=(thresholds,))


def iqm_curve(score_points, reps: Optional[int] = None) -> tuple[np.ndarray, np.ndarray]:
    """The IQM at each point of training, and its (2 x k) interval: ``score_points`` is runs x tasks x points."""
    score_points = np.asarray(score_points, np.float64)
    func = lambda s: _trimmed_mean(np.moveaxis(s, -1, -3).reshape(*s.shape[:-3], s.shape[-1], -1))
    return _estimates("iqm_curve", (score_points,), func, reps)


# -- the cache of the bootstrap's results ------------------------------------------------------------

CACHE_FILE = "bootstrap_cache.json"
CACHE_VERSION = 1


class _Cache:
    def __init__(self, path: Path):
        self.path = path
        try:
            entries = read_json_object(path).get("entries")
        except BadRequest:  # none yet, or not a cache (a link, a FIFO, garbage, nesting too deep): start afresh
            entries = None
        self.entries = entries if isinstance(entries, dict) else {}
        self.used: dict = {}

    def save(self) -> None:
        try:
            write_text(self.path, json.dumps({"version": CACHE_VERSION, "entries": self.used}))
        except OSError:  # a read-only --out: the results are still right, only not cached
            pass


_active: contextvars.ContextVar[Optional[_Cache]] = contextvars.ContextVar("bootstrap_cache", default=None)


@contextlib.contextmanager
def kept_in(folder: Path):
    """Within the block, bootstrap results are read from and written to ``folder``'s cache."""
    cache = _Cache(Path(folder) / CACHE_FILE)
    token = _active.set(cache)
    try:
        yield
    finally:
        _active.reset(token)
    cache.save()


def _key(name: str, arrays, reps: int, seed: int) -> str:
    digest = hashlib.sha256(f"{CACHE_VERSION}|{name}|{reps}|{seed}".encode())
    for array in arrays:
        array = np.ascontiguousarray(array, np.float64)
        digest.update(repr(array.shape).encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def _decoded(entry) -> Optional[tuple[np.ndarray, np.ndarray]]:
    try:
        points, intervals = np.asarray(entry["points"], np.float64), np.asarray(entry["intervals"], np.float64)
    except (KeyError, TypeError, ValueError):
        return None
    return (points, intervals) if intervals.shape == (2, *points.shape) else None


def lookup(name: str, arrays, reps: int, seed: int, compute):
    """``compute()``'s (points, intervals), from the active cache when it holds them for these inputs."""
    cache = _active.get()
    if cache is None:
        return compute()
    key = _key(name, arrays, reps, seed)
    found = _decoded(cache.entries.get(key)) if key in cache.entries else None
    if found is None:
        found = compute()
    cache.used[key] = {"points": found[0].tolist(), "intervals": found[1].tolist()}  # floats round-trip exactly
    return found
