"""Learning curves of the runs: ``curves.png`` (episodic return) and ``ep_len.png``.

As in the paper's Figure 4, each run's episodes are smoothed by a rolling mean over
25 episodes; the seeds of a model are then put on one step grid, drawn as their
mean with a band from the lowest to the highest seed. One panel per environment; runs
of different budgets are separate curves, as they are separate rows of the table.

Each run's series comes from its episode record's chunks and its TensorBoard events after them,
as ``read_run`` read them (``RunRecord.series``), so that a run whose curves cannot be read was
skipped before the table was written; a record made without them reads its folder
(``episode_record.episode_series``).
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np

from ..ppo.run_files import write_figure
from .episode_record import episode_series
from ..ppo.model_names import BASELINE
from .records import RunRecord

__all__ = ["episode_series", "figure_of", "rolling_mean", "seed_band", "series_of", "step_unit", "write", "write_nfe"]

WINDOW = 25
GRID_POINTS = 200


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
