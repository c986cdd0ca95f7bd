"""The paper's Table 1 with spread over seeds: ``table.md`` and ``table.csv``.

One row per environment, model and step count: runs of different budgets never share
a row. Environments come in the order they first appear, each budget of one in
increasing order, ``ppo`` first within it. Each number is the mean over seeds with
its 95% bootstrap interval; delta_time and delta_norm are against the ``ppo`` row of
the same environment and step count (blank where there is none).
"""

from __future__ import annotations

import csv
import math
from collections import OrderedDict
from pathlib import Path

from .models import BASELINE
from .records import RunRecord
from .stats import Estimate, bootstrap_mean, delta_norm, delta_time

COLUMNS = ["Environment", "Model", "Seeds", "Steps", "Final return", "Final ep_len", "Elapsed time", "delta_time",
           "delta_norm", "Eval return"]
MEASURES = {"final_return": "Final return", "final_ep_len": "Final ep_len", "elapsed_s": "Elapsed time",
            "delta_time": "delta_time", "delta_norm": "delta_norm", "eval_return": "Eval return"}


def group(records: list[RunRecord]) -> "OrderedDict[tuple[str, str, int], list[RunRecord]]":
    """Runs by (env, model, steps): environments in order of appearance, then budgets in increasing order,
    ``ppo`` first within each, as in the paper."""
    groups: OrderedDict = OrderedDict()
    for record in records:
        groups.setdefault((record.env_id, record.model, record.steps), []).append(record)
    env_order = list(OrderedDict.fromkeys(env for env, _, _ in groups))
    keys = sorted(groups, key=lambda key: (env_order.index(key[0]), key[2], key[1] != BASELINE))
    return OrderedDict((key, sorted(groups[key], key=lambda r: r.seed)) for key in keys)


def rows(records: list[RunRecord]) -> list[dict]:
    """One dict per (env, model, steps): Estimates for each measure, plus the seeds and ``steps`` (a list of
    the one step count)."""
    groups = group(records)
    result = []
    for (env_id, model, steps), runs in groups.items():
        baseline = groups.get((env_id, BASELINE, steps))
        row = {"env_id": env_id, "model": model, "seeds": sorted(r.seed for r in runs), "steps": [steps]}
        for field in ("final_return", "final_ep_len", "elapsed_s", "eval_return"):
            row[field] = bootstrap_mean([getattr(r, field) for r in runs])
        if baseline is not None and model != BASELINE:
            row["delta_time"] = delta_time([r.elapsed_s for r in runs], [r.elapsed_s for r in baseline])
            row["delta_norm"] = delta_norm([r.final_return for r in runs], [r.final_return for r in baseline])
        result.append(row)
    return result


def duration(seconds: float) -> str:
    """As the paper writes elapsed times: seconds, minutes or hours."""
    if seconds < 120:
        return f"{seconds:.1f} s"
    if seconds < 7200:
        return f"{seconds / 60:.2f} min"
    return f"{seconds / 3600:.3f} hr"


def _cell(estimate: Estimate, show=lambda v: f"{v:.2f}") -> str:
    if estimate is None or math.isnan(estimate.mean):  # no baseline row, or no finished episode
        return "—"
    if math.isnan(estimate.low):
        return f"{show(estimate.mean)} (n={estimate.n})"
    return f"{show(estimate.mean)} [{show(estimate.low)}, {show(estimate.high)}]"


def failures_markdown(failures) -> str:
    """The runs that failed, a row each with the reason: ``failures`` holds (env, model, seed, reason)."""
    lines = ["Failed runs (not in the rows above):", "", "| Environment | Model | Seed | Reason |", "|---|---|---|---|"]
    for env_id, model, seed, reason in failures:
        lines.append(f"| {env_id} | {model} | {seed} | {' '.join(reason.split()).replace('|', '/')} |")
    return "\n".join(lines) + "\n"


def markdown(table_rows: list[dict], failures=()) -> str:
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for row in table_rows:
        steps = "/".join(f"{s:,}" for s in row["steps"])
        cells = [row["env_id"], row["model"], str(len(row["seeds"])), steps, _cell(row["final_return"]),
                 _cell(row["final_ep_len"], lambda v: f"{v:.1f}"), _cell(row["elapsed_s"], duration),
                 _cell(row.get("delta_time"), lambda v: f"{v:.3f}"), _cell(row.get("delta_norm"), lambda v: f"{v:.3f}"),
                 _cell(row["eval_return"])]
        lines.append("| " + " | ".join(cells) + " |")
    note = ("Mean over seeds [95% bootstrap interval]; (n=1) where there is a single seed. Final return and "
            "ep_len: the last 100 training episodes. Eval return: 10 deterministic episodes with the saved "
            "normalization. delta_time = (T - T_ppo) / T_ppo and delta_norm = (R - R_ppo) / |R_ppo| on seed means.")
    text = "\n".join(lines) + "\n\n" + note + "\n"
    return text + "\n" + failures_markdown(failures) if failures else text


def write(table_rows: list[dict], out: Path, failures=()) -> tuple[Path, Path]:
    """table.md (with the failed runs, if any, below the table) and table.csv (the rows' numbers)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    md_path, csv_path = out / "table.md", out / "table.csv"
    md_path.write_text(markdown(table_rows, failures))
    with csv_path.open("w", newline="") as stream:
        writer = csv.writer(stream)
        header = ["environment", "model", "seeds", "steps"]
        for field in MEASURES:
            header += [f"{field}_mean", f"{field}_low", f"{field}_high"]
        writer.writerow(header)
        for row in table_rows:
            line = [row["env_id"], row["model"], " ".join(map(str, row["seeds"])), " ".join(map(str, row["steps"]))]
            for field in MEASURES:
                estimate = row.get(field)
                line += ["", "", ""] if estimate is None else [repr(estimate.mean), repr(estimate.low),
                                                                repr(estimate.high)]
            writer.writerow(line)
    return md_path, csv_path
