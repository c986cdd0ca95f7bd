"""Spread over seeds: means with 95% percentile-bootstrap intervals, and the paper's two deltas.

With a handful of seeds an interval is wide and honest; a single seed has none
(it is reported as the value alone, with n = 1).
"""

from __future__ import annotations

import contextlib
import contextvars
from dataclasses import dataclass

import numpy as np

# Resamples of every bootstrap of a comparison (these means and deltas, and rliable's statistics in
# reliable.py); compare's --bootstrap-resamples sets it for one call. The default keeps the printed digits of
# docs/results' tables stable from one seed of the resampling to another (measured by
# python -m node_rl.bench bootstrap; docs/rl.md gives the figures).
RESAMPLES = 100_000
CONFIDENCE = 0.95
_resamples = contextvars.ContextVar("resamples", default=RESAMPLES)


def resamples() -> int:
    """The number of resamples in force (``RESAMPLES``, or the one ``using_resamples`` set)."""
    return _resamples.get()


@contextlib.contextmanager
def using_resamples(count: int):
    """Every bootstrap within the block draws ``count`` resamples."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"the bootstrap's resamples must be a positive integer, got {count!r}")
    token = _resamples.set(count)
    try:
        yield
    finally:
        _resamples.reset(token)


@dataclass(frozen=True)
class Estimate:
    mean: float
    low: float  # nan when there is one value only
    high: float
    n: int


def _interval(resampled: np.ndarray) -> tuple[float, float]:
    tail = (1 - CONFIDENCE) / 2 * 100
    return float(np.percentile(resampled, tail)), float(np.percentile(resampled, 100 - tail))


def _resampled_means(values: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    picks = rng.integers(0, len(values), size=(resamples(), len(values)))
    return values[picks].mean(axis=1)


def bootstrap_mean(values, seed: int = 0) -> Estimate:
    values = np.asarray(values, np.float64)
    if len(values) < 2:
        return Estimate(float(values.mean()), float("nan"), float("nan"), len(values))
    low, high = _interval(_resampled_means(values, np.random.default_rng(seed)))
    return Estimate(float(values.mean()), low, high, len(values))


def delta_time(model_times, baseline_times, seed: int = 0) -> Estimate:
    """The paper's (T_model - T_ppo) / T_ppo on the seed means; the interval resamples each side's seeds."""
    return _delta(model_times, baseline_times, lambda m, b: (m - b) / b, seed)


def delta_norm(model_returns, baseline_returns, seed: int = 0) -> Estimate:
    """The paper's (R_model - R_ppo) / |R_ppo| on the seed means."""
    return _delta(model_returns, baseline_returns, lambda m, b: (m - b) / np.abs(b), seed)


def _delta(model_values, baseline_values, formula, seed) -> Estimate:
    model_values = np.asarray(model_values, np.float64)
    baseline_values = np.asarray(baseline_values, np.float64)
    point = float(formula(model_values.mean(), baseline_values.mean()))
    n = min(len(model_values), len(baseline_values))
    if n < 2:
        return Estimate(point, float("nan"), float("nan"), n)
    rng = np.random.default_rng(seed)
    low, high = _interval(formula(_resampled_means(model_values, rng), _resampled_means(baseline_values, rng)))
    return Estimate(point, low, high, n)


def csv_fields(estimates) -> list[str]:
    """The (mean, low, high) of each estimate as CSV cells, exact (repr); three blanks where there is none."""
    fields = []
    for estimate in estimates:
        fields += ["", "", ""] if estimate is None else [repr(estimate.mean), repr(estimate.low), repr(estimate.high)]
    return fields
