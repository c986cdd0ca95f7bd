"""A reading of the paper-budget grid before all its seeds are in: one seed's ppo and node-rk4 on one task.

    python docs/results/paper_budget_reading.py Humanoid-v5 [--seed 1] [--out docs/results/paper-budget]

From the committed run folders alone (results/paper-budget/<env>/<model>/seed-<s>: their record chunks and
summary.json; it trains nothing and needs no TensorBoard events), it writes the paper's two plots for the
task, as the paper draws them (a rolling mean over 25 episodes against environment steps in millions):

    <out>/<env>-seed<s>-return.png    Figure 4's panel: episodic return
    <out>/<env>-seed<s>-ep_len.png    Figure 10 (Humanoid-v5) or 9 (HalfCheetah-v5): episode length

and prints, as Markdown, the mean return and length of the last 100 episodes finished by 1M, 3M, 5M, 10M and
15M steps (the definition of summary.json's final_return, taken at each milestone), and the run's final
figures beside the paper's Table 1 row, also written to <out>/<env>-seed<s>.md (docs/results.md copies its rows
from there). A milestone a run has not reached yet is shown as such. Where the record holds the updates'
diagnostics (record/updates chunks), it adds their means between milestones: PPO's approximate KL between the
policy before and after each update, the fraction of ratios clipped, and the policy's entropy.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional

import numpy as np

from node_rl.compare.curves import rolling_mean
from node_rl.compare.curve_chunks import recorded, recorded_until
from node_rl.ppo.run_files import read_json_object, write_figure

REPO = Path(__file__).resolve().parents[2]
GRID = REPO / "results" / "paper-budget"
MODELS = ("ppo", "node-rk4")
MILESTONES = (1_000_000, 3_000_000, 5_000_000, 10_000_000, 15_000_000)
LAST_EPISODES = 100  # what final_return and final_ep_len average (the trainer's episode statistics)
WINDOW = 25  # the paper's rolling mean
# Table 1 of the paper: (steps, final return, final ep_len, elapsed hours) per model
PAPER = {
    "Humanoid-v5": {"ppo": (15_001_600, 530.1929, 104.06, 2.34), "node-rk4": (15_001_600, 3468.7671, 617.37, 13.44)},
    "HalfCheetah-v5": {"ppo": (15_007_744, 1990.3373, 1000, 18.42 / 60),
                       "node-rk4": (15_007_744, 5812.5371, 1000, 3.563)},
}
LENGTH_FIGURE = {"Humanoid-v5": "Figure 10", "HalfCheetah-v5": "Figure 9"}
EPISODE_LIMIT = 1_000  # both tasks' registered time limit: a run's last episode ends within it of the run's end
INTERVALS = tuple(zip((0,) + MILESTONES[:-1], MILESTONES))  # the diagnostics' intervals of steps, between milestones
DIAGNOSTICS = {"approx_kl": ".3f", "clipfrac": ".2f", "entropy": ".1f"}  # the updates chunks' columns, their digits


class NothingToRead(Exception):
    """A run of the reading has not started, or has no record chunk yet."""


def episodes(folder: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(steps, returns, lengths)`` of every episode in the run's committed record chunks, in step order (not
    its events: a run training now writes those while they are read)."""
    table = recorded(folder, "episodes")
    return table[:, 0], table[:, 1], table[:, 2]


def record_reaches_end(folder: Path, summary: dict) -> bool:
    """Whether the committed record holds the run's last episodes: it ends within one episode's time limit of the
    steps its summary.json says the run trained. The lanes write the summary as they train, the record only when
    `paper_budget.sh record` runs, so a run can be finished while its record stops short."""
    return recorded_until(folder) >= summary["total_timesteps"] - EPISODE_LIMIT


def at_milestone(steps: np.ndarray, values: np.ndarray, milestone: int, finished: bool):
    """The mean of the last ``LAST_EPISODES`` values finished by ``milestone``; None before the record gets
    there. A finished run has reached every milestone: the last, 15M, is its budget rounded to whole updates
    (14,999,552 steps)."""
    if not finished and (not len(steps) or steps[-1] < milestone):
        return None
    finished = values[steps <= milestone]
    return float(finished[-LAST_EPISODES:].mean()) if len(finished) else None


def whole_interval(steps: np.ndarray, start: int, end: int, per_update: Optional[float]) -> Optional[np.ndarray]:
    """The mask of the updates logged in ``(start, end]`` when the record holds every one of them (its first
    within one update's steps of ``start``, its last within one of ``end``, no gap wider than one update); None
    where it holds none or only part of the interval."""
    inside = (steps > start) & (steps <= end)
    window = steps[inside]
    if (per_update is None or not len(window) or window[0] > start + per_update or window[-1] <= end - per_update
            or np.diff(window).max(initial=0) > per_update):
        return None
    return inside


def diagnostics_rows(label: str, folder: Path, summary: dict, finished: bool) -> list[str]:
    """The table rows of the run's update diagnostics, each opening with ``label`` (the row's first cells): the mean
    over the updates in each interval; "not reached" where the record has not got to the interval's end (as the
    milestones' table says), and "not recorded" where it holds none or only part of the interval: an earlier
    segment's events were not on the machine that wrote the chunks."""
    table = recorded(folder, "updates")
    steps = table[:, 0]
    per_update = float(np.diff(steps).min()) if len(steps) > 1 else None  # the steps of one update's rollout
    # per interval, the rows it averages, or why it has no mean: the same for every diagnostic
    coverage = []
    for start, end in INTERVALS:
        if finished:  # a finished run's budget is whole updates, short of 15M
            end = min(end, summary["total_timesteps"])
        if (finished and start >= end) or (len(steps) and steps[-1] < end):
            coverage.append("not reached")
        else:
            inside = whole_interval(steps, start, end, per_update)
            coverage.append("not recorded" if inside is None else inside)
    lines = []
    for column, (name, digits) in enumerate(DIAGNOSTICS.items(), start=1):
        cells = [rows if isinstance(rows, str) else format(table[rows, column].mean(), digits) for rows in coverage]
        lines.append(f"| {label} | {name} | " + " | ".join(cells) + " |")
    return lines


def interval_headers() -> str:
    """The diagnostics tables' interval columns, as both the reading and the whole section head them."""
    return " | ".join(f"{a // 1_000_000}-{b // 1_000_000}M" for a, b in INTERVALS)


def plot(runs: dict, column: int, ylabel: str, title: str, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    figure, axis = plt.subplots(figsize=(6, 4))
    for model, (steps, *series) in runs.items():
        axis.plot(steps / 1e6, rolling_mean(series[column], WINDOW), label=model, linewidth=1)
    axis.set_xlabel("environment steps (millions)")
    axis.set_ylabel(f"{ylabel} (rolling mean of {WINDOW} episodes)")
    axis.set_title(title)
    axis.legend()
    figure.tight_layout()
    write_figure(path, figure, dpi=110)
    plt.close(figure)


def link_prefix(out: Path) -> str:
    """The plots' folder as docs/results.md links it (relative to docs/), or its name where it lies elsewhere."""
    try:
        return out.resolve().relative_to(REPO / "docs").as_posix()
    except ValueError:
        return out.name


def number_cell(value, digits: int, missing: str = "not reached") -> str:
    return missing if value is None else f"{value:,.{digits}f}"


def reading(env_id: str, seed: int, grid: Path, out: Path) -> str:
    folders = {model: grid / env_id / model / f"seed-{seed}" for model in MODELS}
    not_recorded = [f"{model} ({folder})" for model, folder in folders.items()
                    if not (folder / "summary.json").is_file() or recorded_until(folder) < 0]
    if not_recorded:
        raise NothingToRead(f"{env_id} seed {seed} has no committed episode record for {' or '.join(not_recorded)}: "
                            "a reading sets both models side by side, so it waits until both have trained and "
                            "`bash docs/results/paper_budget.sh record` has written their chunks")
    runs = {model: episodes(folder) for model, folder in folders.items()}
    # What the record holds, not what the run has trained since (a run training now is ahead of its commit): a run
    # is finished here once its record reaches its end too, and before then shows only the milestones it holds.
    summaries = {model: read_json_object(folder / "summary.json") for model, folder in folders.items()}
    finished = {model: summaries[model]["status"] == "finished" and record_reaches_end(folder, summaries[model])
                for model, folder in folders.items()}
    out.mkdir(parents=True, exist_ok=True)
    name = f"{env_id}-seed{seed}"
    plot(runs, 0, "episodic return", f"{env_id}, seed {seed}: return (Figure 4)", out / f"{name}-return.png")
    plot(runs, 1, "episode length", f"{env_id}, seed {seed}: episode length ({LENGTH_FIGURE.get(env_id, '')})",
         out / f"{name}-ep_len.png")
    lines = [f"One seed (seed {seed}) of each model; the mean over the last {LAST_EPISODES} training episodes "
             "finished by each step count (return / episode length).", "",
             "| model | recorded to step | " + " | ".join(f"{m // 1_000_000}M" for m in MILESTONES) + " |",
             "|---|---:|" + "---:|" * len(MILESTONES)]
    for model, (steps, returns, lengths) in runs.items():
        cells = [f"{number_cell(at_milestone(steps, returns, m, finished[model]), 0)} / "
                 f"{number_cell(at_milestone(steps, lengths, m, finished[model]), 0)}" for m in MILESTONES]
        cells = [cell if "not reached" not in cell else "not reached" for cell in cells]
        lines.append(f"| {model} | {int(steps[-1]):,} | " + " | ".join(cells) + " |")
    if env_id in PAPER:
        lines += ["", "| model | recorded to step | last 100 return | last 100 ep_len | the paper's steps | "
                      "the paper's return | the paper's ep_len |", "|---|---:|---:|---:|---:|---:|---:|"]
        for model, (steps, returns, lengths) in runs.items():
            paper_steps, paper_return, paper_length, _ = PAPER[env_id][model]
            lines.append(f"| {model} | {int(steps[-1]):,} | {returns[-LAST_EPISODES:].mean():,.1f} | "
                         f"{lengths[-LAST_EPISODES:].mean():,.1f} | {paper_steps:,} | {paper_return:,.1f} | "
                         f"{paper_length:,.1f} |")
    if any(recorded_until(folder, "updates") >= 0 for folder in folders.values()):
        lines += ["", "Each update's diagnostics, the mean over the updates in each interval of steps:", "",
                  f"| model | diagnostic | {interval_headers()} |", "|---|---|" + "---:|" * len(INTERVALS)]
        for model, folder in folders.items():
            lines += diagnostics_rows(model, folder, summaries[model], finished[model])
    lines += ["", f"![{env_id} seed {seed}: return]({link_prefix(out)}/{name}-return.png) "
                  f"![{env_id} seed {seed}: episode length]({link_prefix(out)}/{name}-ep_len.png)"]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("env_id", choices=sorted(PAPER))
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--grid", type=Path, default=GRID, help="the grid's --out [default: results/paper-budget]")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "paper-budget",
                        help="where the plots go [default: docs/results/paper-budget]")
    args = parser.parse_args(argv)
    try:
        text = reading(args.env_id, args.seed, args.grid, args.out)
    except NothingToRead as error:
        sys.stderr.write(f"{parser.prog}: {error}\n")
        return 2
    # beside the plots, so that docs/results.md copies its rows from a written file (tests/test_docs_claims.py); the
    # printed links are relative to docs/results.md, the file's to the folder it sits in with the plots
    (args.out / f"{args.env_id}-seed{args.seed}.md").write_text(text.replace(f"]({link_prefix(args.out)}/", "]("))
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
