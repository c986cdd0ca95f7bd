"""The comparison's figures: the runs' learning curves, and rliable's two plots across environments.

``curves.png`` (episodic return) and ``ep_len.png``:

As in the paper's Figure 4, each run's episodes are smoothed by a rolling mean over
25 episodes; the seeds of a model are then put on one step grid, drawn as their
mean with a band from the lowest to the highest seed. One panel per environment; runs
of different budgets are separate curves, as they are separate rows of the table.

Each run's series comes from its episode record's chunks and its TensorBoard events after them,
as ``read_run`` read them (``RunRecord.series``), so that a run whose curves cannot be read was
skipped before the table was written; a record made without them reads its folder
(``curve_chunks.episode_series``).

rliable's two plots, on min-max normalized scores (see ``aggregates``):

- ``performance_profile.png``: for each threshold tau, the fraction of runs (over all tasks) whose
  normalized final return is above tau, with its 95% stratified bootstrap band.
- ``sample_efficiency.png``: the IQM of normalized return at points through training, with its band.
  Tasks train for different budgets (Acrobot 100k steps, MuJoCo 1M), so the x axis is the fraction
  of each run's budget. A run's return at a point is the mean of its last ``FINAL_EPISODES`` training
  episodes there, as its final return is at the end.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np

from ..ppo.run_files import write_figure
from . import reliable
from .curve_chunks import episode_series
from ..ppo.model_names import BASELINE
from .run_records import RETURNS, RunRecord

__all__ = ["episode_series", "figure_of", "performance_profiles", "returns_through_training", "rolling_mean",
           "sample_efficiency", "seed_band", "series_of", "step_unit", "write", "write_nfe"]

WINDOW = 25
GRID_POINTS = 200
THRESHOLDS = np.linspace(0.0, 1.0, 101)
FRACTIONS = np.linspace(0.05, 1.0, 20)
FINAL_EPISODES = 100  # the final return's window (the trainer's last 100 episodes)


def series_of(record: RunRecord, tag: str) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, values)`` of the run's tag: those read with the run, else from its folder."""
    kept = record.series.get(tag)
    return kept if kept is not None else episode_series(record.path, tag)


def step_unit(last_step: int) -> tuple[float, str]:
    """``(divisor, x-axis label)`` for a panel whose runs end at ``last_step``: raw steps below 10,000,
    thousands below a million, millions from there (a 4,096-step run in millions would read 0.000-0.004)."""
    if last_step >= 1_000_000:
        return 1e6, "environment steps (millions)"
    if last_step >= 10_000:
        return 1e3, "environment steps (thousands)"
    return 1.0, "environment steps"


def rolling_mean(values: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """Mean of each value and the ``window - 1`` before it (fewer at the start)."""
    cumulative = np.concatenate([[0.0], np.cumsum(values)])
    counts = np.minimum(np.arange(1, len(values) + 1), window)
    ends = np.arange(1, len(values) + 1)
    return (cumulative[ends] - cumulative[ends - counts]) / counts


def seed_band(series: list[tuple[np.ndarray, np.ndarray]]):
    """``(grid, mean, low, high)`` of smoothed curves on the steps all seeds cover."""
    series = [(s, rolling_mean(v)) for s, v in series if len(s)]
    if not series:
        return None
    start, stop = max(s[0] for s, _ in series), min(s[-1] for s, _ in series)
    grid = np.linspace(start, stop, GRID_POINTS) if stop > start else np.array([start])
    curves = np.stack([np.interp(grid, s, v) for s, v in series])
    return grid, curves.mean(axis=0), curves.min(axis=0), curves.max(axis=0)


def plot(records: list[RunRecord], tag: str, ylabel: str, path: Path) -> Path:
    figure = figure_of(records, tag, ylabel)
    import matplotlib.pyplot as plt  # after figure_of has chosen the Agg back end
    write_figure(path, figure, dpi=110)
    plt.close(figure)
    return path


def figure_of(records: list[RunRecord], tag: str, ylabel: str):
    """The figure ``plot`` saves: one panel per environment, its steps in a unit that suits its runs."""
    import matplotlib
    matplotlib.use("Agg")  # files only: no display needed
    import matplotlib.pyplot as plt

    by_env: OrderedDict = OrderedDict()
    for record in records:
        by_env.setdefault(record.env_id, OrderedDict()).setdefault((record.model, record.steps), []).append(record)
    figure, axes = plt.subplots(1, len(by_env), figsize=(5 * len(by_env), 3.8), squeeze=False)
    for axis, (env_id, models) in zip(axes[0], by_env.items()):
        several_budgets = len({steps for _, steps in models}) > 1
        divisor, xlabel = step_unit(max(steps for _, steps in models))
        for (model, steps), runs in models.items():
            band = seed_band([series_of(r, tag) for r in runs])
            if band is None:
                continue
            grid, mean, low, high = band
            budget = f", {steps:,} steps" if several_budgets else ""
            line, = axis.plot(grid / divisor, mean, label=f"{model}{budget} (n={len(runs)})")
            axis.fill_between(grid / divisor, low, high, color=line.get_color(), alpha=0.2)
        axis.set_title(env_id)
        axis.set_xlabel(xlabel)
        axis.set_ylabel(ylabel)
        if axis.lines:
            axis.legend(fontsize=8)
    figure.tight_layout()
    return figure


def write(records: list[RunRecord], out: Path) -> tuple[Path, Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return (plot(records, "charts/episodic_return", f"episodic return (rolling mean of {WINDOW})", out / "curves.png"),
            plot(records, "charts/episodic_length", f"episode length (rolling mean of {WINDOW})", out / "ep_len.png"))


def write_nfe(records: list[RunRecord], out: Path) -> tuple[Path, ...]:
    """nfe.png, the field evaluations per forward pass through training, when a NODE model is among the runs
    (an adaptive or implicit solver's count changes as the field is learned); () otherwise."""
    node_runs = [r for r in records if r.model != BASELINE]
    if not node_runs:
        return ()
    Path(out).mkdir(parents=True, exist_ok=True)
    return (plot(node_runs, "ode/nfe", f"NFE per forward pass (rolling mean of {WINDOW} updates)",
                 Path(out) / "nfe.png"),)


# -- rliable's plots across environments ------------------------------------------------------------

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
