"""rliable's two plots across environments, on min-max normalized scores (see ``aggregates``).

- ``performance_profile.png``: for each threshold tau, the fraction of runs (over all tasks) whose
  normalized final return is above tau, with its 95% stratified bootstrap band.
- ``sample_efficiency.png``: the IQM of normalized return at points through training, with its band.
  Tasks train for different budgets (Acrobot 100k steps, MuJoCo 1M), so the x axis is the fraction
  of each run's budget. A run's return at a point is the mean of its last ``FINAL_EPISODES`` training
  episodes there, as its final return is at the end.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..ppo.run_files import write_figure
from . import reliable
from .curves import episode_series, series_of
from .records import RETURNS

THRESHOLDS = np.linspace(0.0, 1.0, 101)
FRACTIONS = np.linspace(0.05, 1.0, 20)
FINAL_EPISODES = 100  # the final return's window (the trainer's last 100 episodes)


def _figure():
    import matplotlib
    matplotlib.use("Agg")  # files only: no display needed
    import matplotlib.pyplot as plt
    return plt, *plt.subplots(figsize=(5.5, 3.8))


def _tasks(count: int) -> str:
    return f"{count} task" + ("s" if count != 1 else "")


def _save(plt, figure, path: Path) -> Path:
    figure.tight_layout()
    write_figure(path, figure, dpi=110)
    plt.close(figure)
    return path


def performance_profiles(matrices, path: Path) -> Path:
    plt, figure, axis = _figure()
    for model, scores in matrices.items():
        profile, band = reliable.performance_profile(scores, THRESHOLDS)
        line, = axis.plot(THRESHOLDS, profile, label=f"{model} ({scores.size} runs)")
        axis.fill_between(THRESHOLDS, band[0], band[1], color=line.get_color(), alpha=0.2)
    axis.set_xlabel(r"normalized final return $\tau$")
    axis.set_ylabel(r"fraction of runs with score > $\tau$")
    axis.set_title(f"Performance profile over {_tasks(next(iter(matrices.values())).shape[1])}")
    axis.legend(fontsize=8)
    return _save(plt, figure, path)


def returns_through_training(folder: Path, steps: int) -> np.ndarray:
    """The mean of the last ``FINAL_EPISODES`` episodes' returns at each fraction of the budget (nan before the
    first episode ends)."""
    return returns_at_fractions(*episode_series(folder, RETURNS), steps)


def returns_at_fractions(episode_steps: np.ndarray, returns: np.ndarray, steps: int) -> np.ndarray:
    """``returns_through_training`` of a run's series of episodic returns."""
    cumulative = np.concatenate([[0.0], np.cumsum(returns)])
    ends = np.searchsorted(episode_steps, FRACTIONS * steps, side="right")  # episodes ended by each point
    starts = np.maximum(ends - FINAL_EPISODES, 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ends > 0, (cumulative[ends] - cumulative[starts]) / (ends - starts), np.nan)


def normalized_curves(records, task_list, model: str) -> np.ndarray:
    """runs x tasks x points of the model's normalized returns through training."""
    columns = []
    for task in task_list:
        runs = sorted((r for r in records if (r.model, r.env_id, r.steps) == (model, task.env_id, task.steps)),
                      key=lambda r: r.seed)
        columns.append(np.stack([task.normalize(returns_at_fractions(*series_of(r, RETURNS), r.steps))
                                 for r in runs]))
    return np.stack(columns, axis=1)


def sample_efficiency(records, task_list, models, path: Path) -> Path:
    plt, figure, axis = _figure()
    for model in models:
        curves = normalized_curves(records, task_list, model)
        known = ~np.isnan(curves).any(axis=(0, 1))  # points where every run has finished an episode
        if not known.any():
            continue
        points, band = reliable.iqm_curve(curves[..., known])
        line, = axis.plot(FRACTIONS[known], points, marker=".", label=model)
        axis.fill_between(FRACTIONS[known], band[0], band[1], color=line.get_color(), alpha=0.2)
    axis.set_xlabel("fraction of the training budget")
    axis.set_ylabel("IQM normalized return")
    axis.set_title(f"Sample efficiency over {_tasks(len(task_list))}")
    if axis.lines:  # none when no model has a point where every one of its runs has finished an episode
        axis.legend(fontsize=8)
    return _save(plt, figure, path)
