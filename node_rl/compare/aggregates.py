"""Scores across environments: min-max normalized final returns, and rliable's aggregates of them.

A task is one environment at one budget (runs of different budgets are never pooled, as in the
table). On each task a run's final return R becomes (R - R_random) / (R_best - R_random):
R_random is the random policy's return (``random_policy``), R_best the best final return of any
run of the task. A model enters the aggregates when it has runs on every task, the same number on
each (rliable's scores are a runs x tasks matrix); the others are named in ``aggregates.md``.
"""

from __future__ import annotations

import csv
import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..ppo.errors import BadRequest
from . import reliable
from .models import BASELINE
from .random_policy import random_return
from .records import RunRecord
from .stats import Estimate


@dataclass(frozen=True)
class Task:
    env_id: str
    steps: int
    random_return: float
    best_return: float

    @property
    def name(self) -> str:
        return f"{self.env_id} ({self.steps:,} steps)"

    def normalize(self, value):
        return (np.asarray(value, np.float64) - self.random_return) / (self.best_return - self.random_return)


def tasks(records: list[RunRecord], out: Path) -> "OrderedDict[tuple[str, int], Task]":
    """The tasks of the records, in table order, with their normalization; BadRequest for a task whose runs
    cut episodes differently (the random policy's return would not be theirs)."""
    by_task: OrderedDict = OrderedDict()
    for record in records:
        by_task.setdefault((record.env_id, record.steps), []).append(record)
    result = OrderedDict()
    for (env_id, steps), runs in by_task.items():
        limits = sorted({r.max_episode_steps for r in runs}, key=str)
        if len(limits) > 1:
            raise BadRequest(f"the {env_id} runs of {steps:,} steps cut episodes at different lengths "
                             f"(max_episode_steps {', '.join(map(str, limits))}): their scores cannot share one "
                             "random-policy floor; tabulate them separately")
        returns = [r.final_return for r in runs if not math.isnan(r.final_return)]
        best = max(returns) if returns else float("nan")
        result[env_id, steps] = Task(env_id, steps, random_return(env_id, limits[0], out), best)
    return result


def score_matrices(records: list[RunRecord], task_list: list[Task]):
    """``(matrices, left_out)``: each model's normalized final returns as runs x tasks (runs in seed order),
    for the models that can enter the aggregates, and a line on each model that cannot."""
    runs: OrderedDict = OrderedDict()
    for record in records:
        runs.setdefault(record.model, {}).setdefault((record.env_id, record.steps), []).append(record)
    matrices, left_out = OrderedDict(), []
    for model, by_task in runs.items():
        counts = [len(by_task.get((t.env_id, t.steps), [])) for t in task_list]
        if 0 in counts:
            missing = [t.name for t, c in zip(task_list, counts) if c == 0]
            left_out.append(f"{model}: no runs on {', '.join(missing)}")
        elif len(set(counts)) > 1:
            left_out.append(f"{model}: {', '.join(f'{c} runs on {t.name}' for t, c in zip(task_list, counts))} "
                            "(rliable needs the same number on every task)")
        else:
            columns = [t.normalize([r.final_return for r in sorted(by_task[t.env_id, t.steps], key=lambda r: r.seed)])
                       for t in task_list]
            matrices[model] = np.stack(columns, axis=1)
    return matrices, left_out


def degenerate(task_list: list[Task]) -> list[str]:
    """A line on each task whose scores cannot be normalized: no run beat the random policy."""
    return [f"{t.name}: the best final return ({t.best_return:.2f}) is not above the random policy's "
            f"({t.random_return:.2f})" for t in task_list if not t.best_return > t.random_return]


def _cell(estimate: Estimate) -> str:
    if math.isnan(estimate.mean):
        return "—"
    if math.isnan(estimate.low):
        return f"{estimate.mean:.3f} (n={estimate.n})"
    return f"{estimate.mean:.3f} [{estimate.low:.3f}, {estimate.high:.3f}]"


def summaries(matrices) -> "OrderedDict[str, dict[str, Estimate]]":
    """Per model: IQM, mean and optimality gap, and P(model > ppo) on the same tasks when ppo is there."""
    result = OrderedDict()
    for model, scores in matrices.items():
        result[model] = reliable.aggregates(scores)
        if BASELINE in matrices and model != BASELINE:
            result[model]["P(model > ppo)"] = reliable.probability_of_improvement(scores, matrices[BASELINE])
    return result


COLUMNS = (*reliable.AGGREGATES, "P(model > ppo)")


def markdown(task_list: list[Task], model_summaries, left_out, problems) -> str:
    lines = ["| Model | Runs per task | " + " | ".join(COLUMNS) + " |", "|" + "---|" * (len(COLUMNS) + 2)]
    for model, summary in model_summaries.items():
        n = next(iter(summary.values())).n
        lines.append(f"| {model} | {n} | " + " | ".join(_cell(summary[c]) if c in summary else "—" for c in COLUMNS)
                     + " |")
    lines += ["", "Normalized score = (R - R_random) / (R_best - R_random) per task, R the final return (the last "
              "100 training episodes). IQM, mean and optimality gap over all runs and tasks; 95% stratified "
              "bootstrap intervals (rliable).", "", "| Task | Random policy | Best run |", "|---|---|---|"]
    lines += [f"| {t.name} | {t.random_return:.2f} | {t.best_return:.2f} |" for t in task_list]
    notes = [f"- Not aggregated: {line}" for line in left_out] + [f"- Cannot normalize: {line}" for line in problems]
    return "\n".join(lines + ([""] + notes if notes else [])) + "\n"


def write_csv(path: Path, model_summaries) -> None:
    with path.open("w", newline="") as stream:
        writer = csv.writer(stream)
        parts = [f"{column}_{part}" for column in COLUMNS for part in ("mean", "low", "high")]
        writer.writerow(["model", "runs_per_task", *parts])
        for model, summary in model_summaries.items():
            line = [model, next(iter(summary.values())).n]
            for column in COLUMNS:
                estimate = summary.get(column)
                line += ["", "", ""] if estimate is None else [repr(estimate.mean), repr(estimate.low),
                                                                repr(estimate.high)]
            writer.writerow(line)


def write(records: list[RunRecord], out: Path) -> tuple[Path, ...]:
    """aggregates.md and aggregates.csv, the performance profiles and the sample-efficiency curves."""
    from . import aggregate_plots
    task_list = list(tasks(records, out).values())
    problems = degenerate(task_list)
    matrices, left_out = score_matrices(records, task_list) if not problems else ({}, [])
    model_summaries = summaries(matrices)
    out = Path(out)
    md_path, csv_path = out / "aggregates.md", out / "aggregates.csv"
    md_path.write_text(markdown(task_list, model_summaries, left_out, problems))
    write_csv(csv_path, model_summaries)
    if not matrices:
        return md_path, csv_path
    return (md_path, csv_path, aggregate_plots.performance_profiles(matrices, out / "performance_profile.png"),
            aggregate_plots.sample_efficiency(records, task_list, list(matrices), out / "sample_efficiency.png"))
