"""Scores across environments: min-max normalized final returns, and rliable's aggregates of them.

A task is one environment at one budget (runs of different budgets are never pooled, as in the
table). On each task a run's final return R becomes (R - R_random) / (R_best - R_random):
R_random is the random policy's return (``random_policy``), R_best the best final return of any
run of the task. A model enters the aggregates when it has runs on every task, the same number on
each (rliable's scores are a runs x tasks matrix); the others are named in ``aggregates.md``, as is
each task left out because its scores cannot be normalized.
"""

from __future__ import annotations

import csv
import io
import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..ppo.run_files import write_text
from . import random_policy, reliable
from ..ppo.model_names import BASELINE
from .run_records import RunRecord
from .stats import Estimate, csv_fields
from .table import cell


@dataclass(frozen=True)
class Task:
    env_id: str
    steps: int
    random_policy_return: float
    best_return: float

    @property
    def name(self) -> str:
        return f"{self.env_id} ({self.steps:,} steps)"

    def normalize(self, value):
        floor = self.random_policy_return
        return (np.asarray(value, np.float64) - floor) / (self.best_return - floor)


def tasks(records: list[RunRecord], out: Path) -> tuple[list[Task], list[str]]:
    """``(tasks, problems)``: the tasks of the records that can be normalized, in table order, and a line on
    each that cannot: its runs cut episodes at different lengths (no one random-policy floor is theirs), or
    none of them beat the random policy."""
    by_task: OrderedDict = OrderedDict()
    for record in records:
        by_task.setdefault((record.env_id, record.steps), []).append(record)
    result, problems = [], []
    for (env_id, steps), runs in by_task.items():
        name = f"{env_id} ({steps:,} steps)"
        limits = sorted({r.max_episode_steps for r in runs}, key=str)
        if len(limits) > 1:
            problems.append(f"{name}: its runs cut episodes at different lengths (max_episode_steps "
                            f"{', '.join(map(str, limits))}); tabulate them separately")
            continue
        returns = [r.final_return for r in runs if not math.isnan(r.final_return)]
        task = Task(env_id, steps, random_policy.random_return(env_id, limits[0], out),
                    max(returns) if returns else float("nan"))
        if task.best_return > task.random_policy_return:
            result.append(task)
        else:
            problems.append(f"{name}: the best final return ({task.best_return:.2f}) is not above the random "
                            f"policy's ({task.random_policy_return:.2f})")
    return result, problems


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


def summaries(matrices) -> "OrderedDict[str, dict[str, Estimate]]":
    """Per model: IQM, mean and optimality gap, and P(model > ppo) on the same tasks when ppo is there."""
    result = OrderedDict()
    for model, scores in matrices.items():
        result[model] = reliable.aggregates(scores)
        if BASELINE in matrices and model != BASELINE:
            result[model]["P(model > ppo)"] = reliable.probability_of_improvement(scores, matrices[BASELINE])
    return result


COLUMNS = (*reliable.AGGREGATES, "P(model > ppo)")
# Normalized scores: the point estimates to 3 decimals; the intervals' ends to 2, the digits that the default
# resamples keep from one resampling seed to another (python -m node_rl.bench bootstrap measures it).
show_score = lambda v: f"{v:.3f}"
show_score_bound = lambda v: f"{v:.2f}"


def runs_per_task(summary: dict) -> int:
    return summary[reliable.AGGREGATES[0]].n


def markdown(task_list: list[Task], model_summaries, left_out, problems) -> str:
    lines = ["| Model | Runs per task | " + " | ".join(COLUMNS) + " |", "|" + "---|" * (len(COLUMNS) + 2)]
    for model, summary in model_summaries.items():
        n = runs_per_task(summary)
        cells = (cell(summary.get(column), show_score, show_score_bound) for column in COLUMNS)
        lines.append(f"| {model} | {n} | " + " | ".join(cells) + " |")
    lines += ["", "Normalized score = (R - R_random) / (R_best - R_random) per task, R the final return (the last "
              "100 training episodes). IQM, mean and optimality gap over all runs and tasks; 95% stratified "
              "bootstrap intervals (rliable).", "", "| Task | Random policy | Best run |", "|---|---|---|"]
    lines += [f"| {t.name} | {t.random_policy_return:.2f} | {t.best_return:.2f} |" for t in task_list]
    notes = [f"- Not aggregated: {line}" for line in left_out] + [f"- Cannot normalize, so left out: {line}"
                                                                  for line in problems]
    if model_summaries and BASELINE not in model_summaries:
        notes.append(f"- P(model > ppo) needs {BASELINE} among the aggregated models")
    return "\n".join(lines + ([""] + notes if notes else [])) + "\n"


def write_csv(path: Path, model_summaries) -> None:
    stream = io.StringIO(newline="")
    writer = csv.writer(stream)
    parts = [f"{column}_{part}" for column in COLUMNS for part in ("mean", "low", "high")]
    writer.writerow(["model", "runs_per_task", *parts])
    for model, summary in model_summaries.items():
        writer.writerow([model, runs_per_task(summary), *csv_fields(summary.get(c) for c in COLUMNS)])
    write_text(path, stream.getvalue())


def write(records: list[RunRecord], out: Path) -> tuple[Path, ...]:
    """aggregates.md and aggregates.csv, the performance profiles and the sample-efficiency curves."""
    from . import curves
    task_list, problems = tasks(records, out)
    matrices, left_out = score_matrices(records, task_list) if task_list else ({}, [])
    model_summaries = summaries(matrices)
    out = Path(out)
    md_path, csv_path = out / "aggregates.md", out / "aggregates.csv"
    write_text(md_path, markdown(task_list, model_summaries, left_out, problems))
    write_csv(csv_path, model_summaries)
    if not matrices:
        return md_path, csv_path
    return (md_path, csv_path, curves.performance_profiles(matrices, out / "performance_profile.png"),
            curves.sample_efficiency(records, task_list, list(matrices), out / "sample_efficiency.png"))
