"""The paper-budget grid's whole section, once its 12 runs have finished: every seed of ppo and node-rk4 on both tasks.

    python docs/results/paper_budget_section.py [--partial] [--grid results/paper-budget] [--out DIR]

From committed files alone (each run's summary.json and record chunks, and docs/results/paper_budget_sps.md; it
trains nothing and needs no TensorBoard events) it writes, for docs/results.md to copy from:

    <out>/section.md            the tables, below
    <out>/<env>-return.png      Figure 4's panel: return against steps, each seed faint (the paper's rolling mean
                                of 25 episodes), the seeds' mean per 100k steps bold
    <out>/<env>-ep_len.png      Figure 10 (Humanoid-v5) or 9 (HalfCheetah-v5): episode length, the same way

The tables give the mean over seeds with its 95% bootstrap interval, then each seed's own value:

- final return, final episode length and delta_norm (the paper's Table 1), beside the paper's figures;
- time: the grid's own training time per run, and the time 15M steps take alone on the machine with delta_time,
  from the SPS that docs/results/paper_budget_sps.sh measured with nothing else running. The grid's time cannot
  give delta_time: it runs two at a time, beside other work and across sessions. Each measurement there times
  both models within minutes of each other, so delta_time is paired within a measurement, and its interval is
  over the measurements (the machine's speed changed twofold between days, which an unpaired resampling would
  count as spread);
- rliable's IQM of the final return and P(node-rk4 > ppo), by compare's statistics;
- the return and length at 1M, 3M, 5M, 10M and 15M steps (the last 100 episodes finished by each);
- where the record holds them (record/updates chunks), each seed's update diagnostics between those milestones:
  approx_kl, clipfrac and entropy, as the one-seed reading gives them;
- what trained each run (its provenance.json), as compare's tables give it, and which machine trained which steps:
  the grid spans sessions on machines that need not share a CPU, and the same seed gives other bits on another.

It refuses (exit 2, naming them) while any of the 12 runs has not finished, a diverged one included (compare
does not train that again until its folder is deleted); ``--partial`` tabulates the finished ones, and says which
are missing, for a look before the end.
"""

from __future__ import annotations

import argparse
import functools
import re
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the one-seed reading beside it, however this is loaded
import paper_budget_reading as one_seed  # noqa: E402

from node_rl.compare import machines, reliable  # noqa: E402
from node_rl.compare.curves import rolling_mean  # noqa: E402
from node_rl.compare.curve_chunks import recorded_until  # noqa: E402
from node_rl.compare.stats import bootstrap_mean, delta_norm  # noqa: E402
from node_rl.compare.table import cell  # noqa: E402
from node_rl.ppo.run_files import read_json_object, write_figure, write_text  # noqa: E402

ENVS = ("Humanoid-v5", "HalfCheetah-v5")
SEEDS = (1, 2, 3)
BUDGET = 14_999_552  # 15M steps as whole updates of 2,048
SPS_FILE = Path(__file__).resolve().parent / "paper_budget_sps.md"
TORSO = {"ppo": "mlp", "node-rk4": "node"}  # the model's torso, as paper_budget_sps.sh names its runs
# The bold curve is the seeds' mean per bin of this many steps, each seed's episodes in the bin averaged first.
# Bins, not the faint curves' rolling mean of 25: on Humanoid-v5 (25 episodes are about 2,700 steps) that curve
# sampled at a few hundred points is a sample of its noise, and drawn at every episode it is a solid band.
MEAN_BIN_STEPS = 100_000


class NotFinished(Exception):
    """A run the section needs has not finished (or a whole cell has none, with --partial)."""


def finished_runs(grid: Path) -> tuple[dict, list[str]]:
    """``({(env, model): {seed: run}}, names of the runs not finished)``; a run is its summary and episodes."""
    runs, missing = {}, []
    for env_id in ENVS:
        for model in one_seed.MODELS:
            for seed in SEEDS:
                folder = grid / env_id / model / f"seed-{seed}"
                name = f"{env_id} {model} seed {seed}"
                summary = read_json_object(folder / "summary.json") if (folder / "summary.json").is_file() else {}
                if summary.get("status") == "diverged":  # compare leaves it so: training it again would diverge
                    reason = summary.get("reason") if isinstance(summary.get("reason"), str) else "no reason given"
                    missing.append(f"{name} (diverged: {reason}; the grid does not train it again until its folder "
                                   "is deleted)")
                    continue
                if summary.get("status") != "finished":
                    missing.append(name)
                    continue
                if not one_seed.record_reaches_end(folder, summary):
                    ends = recorded_until(folder)
                    record = "no committed record" if ends < 0 else f"a committed record to step {ends:,} only"
                    missing.append(f"{name} (finished, with {record}: `bash docs/results/paper_budget.sh record` "
                                   "adds the rest)")
                    continue
                steps, returns, lengths = one_seed.episodes(folder)
                runs.setdefault((env_id, model), {})[seed] = {
                    "summary": summary, "steps": steps, "returns": returns, "lengths": lengths, "folder": folder}
    return runs, missing


def alone_rates(path: Path = SPS_FILE) -> list[dict]:
    """Each measurement of paper_budget_sps.md (a ``## Run N`` section): ``{(env, torso): steady SPS}`` by default
    (no --compile, as the grid trains), its steady rate after the first two updates."""
    measurements = []
    row = re.compile(r"^\| (\S+) \| (mlp|node) \| [\d,]+ \| ([\d,]+) \|")
    for line in path.read_text().splitlines():
        if line.startswith("## Run "):
            measurements.append({})
        elif measurements and (match := row.match(line)):
            measurements[-1][match[1], match[2]] = float(match[3].replace(",", ""))
    complete = [m for m in measurements if len(m) == len(ENVS) * len(TORSO)]
    if not complete:
        raise NotFinished(f"{path} holds no measurement of all four cells (a '## Run N' section with a row for each "
                          "task and torso): docs/results/paper_budget_sps.sh, run alone, writes one")
    return complete


def _hours(seconds: float) -> str:  # one unit in the time table: the paper's times run from 18 minutes to 13 hours
    return f"{seconds / 3600:.3f} hr"


_one_decimal = functools.partial(one_seed.number_cell, digits=1)  # a return or length, as the paper's columns


def _seed_cells(values: dict, show) -> str:
    return "; ".join(f"{seed}: {show(value)}" for seed, value in values.items())


def _paper(env_id: str) -> dict:
    paper = one_seed.PAPER[env_id]
    ppo_return, ppo_hours = paper["ppo"][1], paper["ppo"][3]
    return {model: {"return": r, "ep_len": length, "hours": hours, "delta_norm": (r - ppo_return) / abs(ppo_return),
                    "delta_time": (hours - ppo_hours) / ppo_hours} for model, (_, r, length, hours) in paper.items()}


def results_table(runs: dict) -> list[str]:
    lines = ["| Environment | Model | Seeds | Final return | By seed | Final ep_len | By seed | delta_norm | By seed | "
             "The paper's return | The paper's ep_len | The paper's delta_norm |", "|---|---|---:|" + "---|" * 9]
    for env_id in ENVS:
        baseline = runs.get((env_id, "ppo"))
        for model in one_seed.MODELS:
            seeds = runs.get((env_id, model))
            if not seeds or not baseline:
                continue
            returns = {s: run["summary"]["final_return"] for s, run in seeds.items()}
            lengths = {s: run["summary"]["final_ep_len"] for s, run in seeds.items()}
            ppo_returns = {s: run["summary"]["final_return"] for s, run in baseline.items()}
            norm, norm_by_seed = "—", "—"
            if model != "ppo":
                norm = cell(delta_norm(list(returns.values()), list(ppo_returns.values())), lambda v: f"{v:+.3f}")
                # the same seed number of each model: the seeds are not paired in any other sense
                norm_by_seed = _seed_cells({s: (r - ppo_returns[s]) / abs(ppo_returns[s]) for s, r in returns.items()
                                            if s in ppo_returns}, lambda v: f"{v:+.3f}")
            paper = _paper(env_id)[model]
            mean_return = cell(bootstrap_mean(list(returns.values())), _one_decimal)
            lines.append(f"| {env_id} | {model} | {len(seeds)} | {mean_return} | "
                         f"{_seed_cells(returns, _one_decimal)} | "
                         f"{cell(bootstrap_mean(list(lengths.values())), _one_decimal)} | "
                         f"{_seed_cells(lengths, _one_decimal)} | {norm} | {norm_by_seed} | "
                         f"{paper['return']:,.1f} | {paper['ep_len']:,.1f} | "
                         + ("—" if model == "ppo" else f"{paper['delta_norm']:+.2f}") + " |")
    return lines


def time_table(runs: dict, measurements: list[dict]) -> list[str]:
    lines = ["| Environment | Model | Grid training time | By seed | 15M steps alone | delta_time alone | "
             "By measurement | The paper's elapsed time | The paper's delta_time |", "|---|---|" + "---|" * 7]
    for env_id in ENVS:
        for model in one_seed.MODELS:
            seeds = runs.get((env_id, model))
            if not seeds:
                continue
            grid_times = {s: run["summary"]["elapsed_s"] for s, run in seeds.items()}
            alone = [BUDGET / m[env_id, TORSO[model]] for m in measurements]
            delta, by_measurement = "—", "—"
            if model != "ppo":
                deltas = [m[env_id, "mlp"] / m[env_id, TORSO[model]] - 1 for m in measurements]  # T/T_ppo - 1
                delta = cell(bootstrap_mean(deltas), lambda v: f"{v:+.2f}")
                by_measurement = "; ".join(f"{d:+.2f}" for d in deltas)
            paper = _paper(env_id)[model]
            lines.append(f"| {env_id} | {model} | {cell(bootstrap_mean(list(grid_times.values())), _hours)} | "
                         f"{_seed_cells(grid_times, _hours)} | {cell(bootstrap_mean(alone), _hours)} | {delta} | "
                         f"{by_measurement} | {_hours(paper['hours'] * 3600)} | "
                         + ("—" if model == "ppo" else f"{paper['delta_time']:+.2f}") + " |")
    return lines


def reliable_table(runs: dict) -> list[str]:
    lines = ["| Environment | IQM final return, ppo | IQM final return, node-rk4 | P(node-rk4 > ppo) |",
             "|---|---|---|---|"]
    for env_id in ENVS:
        if (env_id, "ppo") not in runs or (env_id, "node-rk4") not in runs:
            continue
        returns = {model: [run["summary"]["final_return"] for run in runs[env_id, model].values()]
                   for model in one_seed.MODELS}
        lines.append(f"| {env_id} | {cell(reliable.iqm(returns['ppo']), _one_decimal)} | "
                     f"{cell(reliable.iqm(returns['node-rk4']), _one_decimal)} "
                     f"| {cell(reliable.probability_of_improvement(returns['node-rk4'], returns['ppo']))} |")
    return lines


def milestones_table(runs: dict) -> list[str]:
    """A row per model (the seeds' mean and interval), then a row per seed, of return / length at each milestone."""
    lines = ["| Environment | Model | " + " | ".join(f"{m // 1_000_000}M" for m in one_seed.MILESTONES) + " |",
             "|---|---|" + "---|" * len(one_seed.MILESTONES)]
    for env_id in ENVS:
        for model in one_seed.MODELS:
            seeds = runs.get((env_id, model))
            if not seeds:
                continue
            by_seed = {s: [(one_seed.at_milestone(run["steps"], run["returns"], m, True),
                            one_seed.at_milestone(run["steps"], run["lengths"], m, True)) for m in one_seed.MILESTONES]
                       for s, run in seeds.items()}
            means = [f"{cell(bootstrap_mean([by_seed[s][i][0] for s in seeds]), lambda v: f'{v:,.0f}')} / "
                     f"{statistics.fmean(by_seed[s][i][1] for s in seeds):,.0f}"  # the length: its mean alone
                     for i in range(len(one_seed.MILESTONES))]
            lines.append(f"| {env_id} | {model} | " + " | ".join(means) + " |")
            for seed, values in by_seed.items():
                lines.append(f"| {env_id} | {model} seed {seed} | "
                             + " | ".join(f"{r:,.0f} / {length:,.0f}" for r, length in values) + " |")
    return lines


def diagnostics_table(runs: dict) -> list[str]:
    """Each run's update diagnostics between milestones (the one-seed reading's table, a row per seed and
    diagnostic); nothing where no run's record holds any."""
    if not any(recorded_until(run["folder"], "updates") >= 0 for seeds in runs.values() for run in seeds.values()):
        return []
    lines = [f"| Environment | Model | Seed | Diagnostic | {one_seed.interval_headers()} |",
             "|---|---|---|---|" + "---:|" * len(one_seed.INTERVALS)]
    for (env_id, model), seeds in runs.items():
        for seed, run in sorted(seeds.items()):
            lines += one_seed.diagnostics_rows(f"{env_id} | {model} | {seed}", run["folder"], run["summary"], True)
    return lines + ["", "Each update's diagnostics (the runs' record/updates chunks): the mean over the updates in "
                        "each interval of steps of PPO's approximate KL between the policy before and after an update, "
                        "the fraction of probability ratios clipped, and the policy's entropy; \"not recorded\" where "
                        "the record holds none or only part of the interval.", ""]


def machines_part(runs: dict) -> list[str]:
    """compare's provenance section for the runs, then a row per run: which machine trained which of its steps."""
    named = {(env_id, model, seed): machines.RunMachines.of(run["folder"], f"{env_id} {model} seed {seed}")
             for (env_id, model), seeds in runs.items() for seed, run in sorted(seeds.items())}
    names = machines.letters(machines.machines_of(list(named.values())))
    lines = [machines.markdown(list(named.values())).rstrip("\n"), "",
             "| Environment | Model | Seed | Trained on |", "|---|---|---|---|"]
    for (env_id, model, seed), record in named.items():
        lines.append(f"| {env_id} | {model} | {seed} | {machines.by_step(record, names)} |")
    return lines


def binned_mean(series: list[tuple[np.ndarray, np.ndarray]], bin_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """``(bin centres, mean)``: per bin of ``bin_steps`` steps over the steps every seed covers, the mean over
    seeds of each seed's mean episode value in the bin (a bin some seed has no episode in is left out)."""
    stop = min(steps[-1] for steps, _ in series)
    edges = np.arange(0, stop + bin_steps, bin_steps)
    per_seed = []
    for steps, values in series:
        covered = steps <= stop
        index = np.digitize(steps[covered], edges[1:], right=True)
        sums = np.bincount(index, values[covered], minlength=len(edges) - 1)
        counts = np.bincount(index, minlength=len(edges) - 1)
        with np.errstate(invalid="ignore", divide="ignore"):
            per_seed.append(sums / counts)
    means = np.stack(per_seed).mean(axis=0)
    kept = np.isfinite(means)
    return ((edges[:-1] + edges[1:]) / 2)[kept], means[kept]


def plot(runs: dict, env_id: str, column: str, ylabel: str, title: str, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    figure, axis = plt.subplots(figsize=(6, 4.6))
    for model, color in zip(one_seed.MODELS, ("tab:blue", "tab:orange")):
        seeds = runs.get((env_id, model), {})
        for index, run in enumerate(seeds.values()):
            axis.plot(run["steps"] / 1e6, rolling_mean(run[column], one_seed.WINDOW), color=color, alpha=0.25,
                      linewidth=0.6, label=f"{model}, each seed" if index == 0 else None)
        if seeds:
            centres, mean = binned_mean([(run["steps"], run[column]) for run in seeds.values()], MEAN_BIN_STEPS)
            seed_count = f"{len(seeds)} seed" + "s" * (len(seeds) != 1)
            axis.plot(centres / 1e6, mean, color=color, linewidth=2,
                      label=f"{model}, mean of {seed_count} per {MEAN_BIN_STEPS // 1000}k steps")
    axis.set_xlabel("environment steps (millions)")
    axis.set_ylabel(f"{ylabel} (rolling mean of {one_seed.WINDOW} episodes)")
    axis.set_title(title)
    # below the axes: inside them, wherever it goes, it hides one of the seeds' curves
    axis.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, fontsize="small", frameon=False)
    figure.tight_layout()
    write_figure(path, figure, dpi=110)
    plt.close(figure)


def section(grid: Path, out: Path, partial: bool = False, sps_file: Path = SPS_FILE) -> str:
    runs, missing = finished_runs(grid)
    if missing and not partial:
        raise NotFinished(f"{len(missing)} of 12 runs have not finished (or have no committed record): "
                          f"{', '.join(missing)}; --partial tabulates the finished ones")
    if not any((env_id, "ppo") in runs and (env_id, "node-rk4") in runs for env_id in ENVS):
        raise NotFinished("no task has a finished run of both models yet, so there is nothing to set side by side")
    measurements = alone_rates(sps_file)
    out.mkdir(parents=True, exist_ok=True)
    images = []
    for env_id in ENVS:
        if (env_id, "ppo") not in runs and (env_id, "node-rk4") not in runs:
            continue
        for column, label, figure in (("returns", "return", "Figure 4"),
                                      ("lengths", "ep_len", one_seed.LENGTH_FIGURE[env_id])):
            name = f"{env_id}-{label}.png"
            plot(runs, env_id, column, "episodic return" if label == "return" else "episode length",
                 f"{env_id}: {'return' if label == 'return' else 'episode length'} ({figure})", out / name)
            images.append(f"![{env_id}: {label}]({one_seed.link_prefix(out)}/{name})")
    head = (f"Mean over seeds [95% bootstrap interval]; (n=1) where there is a single seed; then each seed's own "
            f"value (seed: value). Final return and ep_len: the last {one_seed.LAST_EPISODES} training episodes of "
            f"{BUDGET:,} steps. delta_norm = (R_node-rk4 - R_ppo) / |R_ppo| on the seeds' mean returns, as compare's "
            "tables compute it (its interval resamples each model's seeds apart: they are not paired); by seed, "
            "each seed's run against ppo's run of the same seed number. With three seeds, a percentile bootstrap "
            "interval of a mean is the range of the three values (all three draws are the lowest in 1 of 27 "
            "resamples, more than 2.5%), the IQM of three runs is their mean, and P(node-rk4 > ppo) compares 3 x 3 "
            "runs: the intervals say how far three seeds spread, no more.")
    if missing:
        head = (f"**Partial: {12 - len(missing)} of 12 runs have finished.** Not tabulated: {', '.join(missing)}. "
                + head)
    time_note = (f"Grid training time: each run's elapsed_s, two runs at a time on 2 cores, beside other work, "
                 "segments trained on another machine included (the provenance table below names them). 15M "
                 f"steps alone: {BUDGET:,} steps at the steady SPS measured alone by "
                 f"docs/results/paper_budget_sps.sh, over its {len(measurements)} measurements "
                 "(docs/results/paper_budget_sps.md); delta_time alone = SPS_ppo / SPS_node-rk4 - 1 within each "
                 "measurement, then their mean. The measurements printed whole SPS, so a delta here may differ by "
                 "0.01 from the one printed beside them (from unrounded rates).")
    return "\n".join([head, "", *results_table(runs), "", *time_table(runs, measurements), "", time_note, "",
                      *reliable_table(runs), "", *milestones_table(runs), "",
                      "Return / episode length at each milestone: the mean of the last "
                      f"{one_seed.LAST_EPISODES} training episodes finished by it (its interval is the return's).",
                      "", *diagnostics_table(runs), *machines_part(runs), "", " ".join(images)]) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--partial", action="store_true", help="tabulate the finished runs before all 12 have")
    parser.add_argument("--grid", type=Path, default=one_seed.GRID, help="the grid's --out [results/paper-budget]")
    parser.add_argument("--out", type=Path, default=one_seed.REPO / "docs" / "results" / "paper-budget",
                        help="where section.md and the plots go [docs/results/paper-budget]")
    args = parser.parse_args(argv)
    try:
        text = section(args.grid, args.out, args.partial)
    except NotFinished as error:
        sys.stderr.write(f"{parser.prog}: {error}\n")
        return 2
    # beside the plots, as the one-seed reading's (tests/test_docs_claims.py checks docs/results.md's rows against it)
    write_text(args.out / "section.md", text.replace(f"]({one_seed.link_prefix(args.out)}/", "]("))
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
