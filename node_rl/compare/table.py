"""The paper's Table 1 with spread over seeds: ``table.md`` and ``table.csv``.

One row per environment, model and step count: runs of different budgets never share
a row. Environments come in the order they first appear, each budget of one in
increasing order, ``ppo`` first within it. Each number is the mean over seeds with
its 95% bootstrap interval; delta_time and delta_norm are against the ``ppo`` row of
the same environment and step count (blank where there is none).
"""

from __future__ import annotations

import csv
import io
import math
from collections import OrderedDict
from pathlib import Path
from typing import Optional

from ..ppo.run_files import write_text
from ..ppo.model_names import BASELINE
from . import reliable
from .run_records import RunRecord
from .stats import Estimate, bootstrap_mean, csv_fields, delta_norm, delta_time

COLUMNS = ["Environment", "Model", "Seeds", "Steps", "Final return", "By seed", "Final ep_len", "Elapsed time",
           "delta_time", "delta_norm", "Eval return", "NFE"]
RELIABLE_COLUMNS = ["Environment", "Model", "Seeds", "Steps", "IQM final return", "P(model > ppo)"]
MEASURES = {"final_return": "Final return", "final_ep_len": "Final ep_len", "elapsed_s": "Elapsed time",
            "delta_time": "delta_time", "delta_norm": "delta_norm", "eval_return": "Eval return",
            "mean_nfe": "NFE", "iqm_final_return": "IQM final return", "p_improvement": "P(model > ppo)"}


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
        returns = [r.final_return for r in runs]
        row = {"env_id": env_id, "model": model, "seeds": [r.seed for r in runs], "steps": [steps],
               "by_seed": returns, "iqm_final_return": reliable.iqm(returns)}
        for field in ("final_return", "final_ep_len", "elapsed_s", "eval_return", "mean_nfe"):
            row[field] = bootstrap_mean([getattr(r, field) for r in runs])
        if baseline is not None and model != BASELINE:
            baseline_returns = [r.final_return for r in baseline]
            row["delta_time"] = delta_time([r.elapsed_s for r in runs], [r.elapsed_s for r in baseline])
            row["delta_norm"] = delta_norm(returns, baseline_returns)
            row["p_improvement"] = reliable.probability_of_improvement(returns, baseline_returns)
        result.append(row)
    return result


def duration(seconds: float) -> str:
    """As the paper writes elapsed times: seconds, minutes or hours."""
    if seconds < 120:
        return f"{seconds:.1f} s"
    if seconds < 7200:
        return f"{seconds / 60:.2f} min"
    return f"{seconds / 3600:.3f} hr"


def cell(estimate: Optional[Estimate], show=lambda v: f"{v:.2f}", show_bound=None) -> str:
    """``mean [low, high]``; ``show_bound`` writes the interval's ends where they carry fewer digits than the
    mean (a bootstrap's ends move with its resampling, the mean does not)."""
    if estimate is None or math.isnan(estimate.mean):  # no baseline row, or no finished episode
        return "—"
    if math.isnan(estimate.low):
        return f"{show(estimate.mean)} (n={estimate.n})"
    bound = show_bound or show
    return f"{show(estimate.mean)} [{bound(estimate.low)}, {bound(estimate.high)}]"


def split_budgets(cells) -> list[str]:
    """A line for each environment and model whose runs have different budgets, and so got a row each:
    ``cells`` are the (env, model, steps) of the rows."""
    budgets: OrderedDict = OrderedDict()
    for env_id, model, steps in cells:
        budgets.setdefault((env_id, model), []).append(steps)
    return [f"{env_id} {model}: runs of {len(steps)} budgets ({', '.join(f'{s:,}' for s in sorted(steps))} steps) "
            "are a row each; rows and aggregates never pool runs of different budgets"
            for (env_id, model), steps in budgets.items() if len(steps) > 1]


def failures_markdown(failures) -> str:
    """The runs that failed, a row each with the reason: ``failures`` holds (env, model, seed, reason)."""
    lines = ["Failed runs (not in the rows above):", "", "| Environment | Model | Seed | Reason |", "|---|---|---|---|"]
    for env_id, model, seed, reason in failures:
        lines.append(f"| {env_id} | {model} | {seed} | {' '.join(reason.split()).replace('|', '/')} |")
    return "\n".join(lines) + "\n"


def _header(columns) -> list[str]:
    return ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]


def _by_seed(row: dict) -> str:
    values = ("—" if math.isnan(v) else f"{v:.1f}" for v in row["by_seed"])
    return "; ".join(f"{seed}: {value}" for seed, value in zip(row["seeds"], values))


def markdown(table_rows: list[dict], failures=(), provenance_text: str = "") -> str:
    lines, reliable_lines = _header(COLUMNS), _header(RELIABLE_COLUMNS)
    for row in table_rows:
        first = [row["env_id"], row["model"], str(len(row["seeds"])), "/".join(f"{s:,}" for s in row["steps"])]
        cells = [cell(row["final_return"]), _by_seed(row), cell(row["final_ep_len"], lambda v: f"{v:.1f}"),
                 cell(row["elapsed_s"], duration), cell(row.get("delta_time"), lambda v: f"{v:.3f}"),
                 cell(row.get("delta_norm"), lambda v: f"{v:.3f}"), cell(row["eval_return"]),
                 cell(row["mean_nfe"], lambda v: f"{v:.1f}")]
        lines.append("| " + " | ".join(first + cells) + " |")
        reliable_cells = [cell(row["iqm_final_return"]), cell(row.get("p_improvement"), lambda v: f"{v:.2f}")]
        reliable_lines.append("| " + " | ".join(first + reliable_cells) + " |")
    note = ("Mean over seeds [95% bootstrap interval]; (n=1) where there is a single seed. By seed: each "
            "seed's final return (seed: return). Final return and ep_len: the last 100 training episodes. Eval "
            "return: 10 deterministic episodes with the saved normalization. delta_time = (T - T_ppo) / T_ppo and "
            "delta_norm = (R - R_ppo) / |R_ppo| on seed means. NFE: field evaluations per forward pass of the "
            "ODE block, the mean over training of each run's ode/nfe, then over seeds.")
    reliable_note = ("rliable (Agarwal et al., 2021) on the final returns: the interquartile mean over seeds, and "
                     "the probability that a run of the model has a higher final return than a run of ppo, each "
                     "with a 95% stratified bootstrap interval. With fewer than 4 seeds the IQM trims nothing and is "
                     "the mean.")
    splits = [f"Split: {line}." for line in split_budgets((r["env_id"], r["model"], r["steps"][0]) for r in table_rows)]
    text = "\n".join(lines + ["", note, *splits, "", *reliable_lines, "", reliable_note]) + "\n"
    text += "\n" + provenance_text if provenance_text else ""
    return text + "\n" + failures_markdown(failures) if failures else text


def write(table_rows: list[dict], out: Path, failures=(), provenance_text: str = "") -> tuple[Path, Path]:
    """table.md (with the runs' provenance and the failed runs, if any, below the table) and table.csv (the rows'
    numbers)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    md_path, csv_path = out / "table.md", out / "table.csv"
    write_text(md_path, markdown(table_rows, failures, provenance_text))
    stream = io.StringIO(newline="")
    writer = csv.writer(stream)
    header = ["environment", "model", "seeds", "steps", "final_return_by_seed"]
    for field in MEASURES:
        header += [f"{field}_mean", f"{field}_low", f"{field}_high"]
    writer.writerow(header)
    for row in table_rows:
        line = [row["env_id"], row["model"], " ".join(map(str, row["seeds"])), " ".join(map(str, row["steps"])),
                " ".join(map(repr, row["by_seed"]))]
        writer.writerow(line + csv_fields(row.get(field) for field in MEASURES))
    write_text(csv_path, stream.getvalue())
    return md_path, csv_path
