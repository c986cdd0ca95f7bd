"""Bootstrap benchmark: ``python -m node_rl.bench bootstrap``.

1. Stable digits. On the committed 1M-step results of the paper's six tasks (docs/results/<task>/table.csv,
   ppo and node-rk4, 3 seeds each, normalized with each task's cached random-policy return), every interval
   endpoint that compare prints from the returns (the table's final-return mean, IQM, P(model > ppo) and
   delta_norm per task; the aggregates' IQM, mean, optimality gap and P(model > ppo)) is computed with
   ``--seeds`` different resampling seeds, for several numbers of resamples. It prints how many printed
   endpoints are not the same text under every seed, the largest difference in units of the last printed
   digit, and the seconds one set of statistics takes.
2. ``compare --runs`` on two finished tiny runs (CartPole-v1, ppo seeds 1 and 2, 2,048 steps, trained
   here first): a first call warms the random-policy and evaluation caches; then the wall time of a call
   with the bootstrap cache removed (every interval computed) and of one with it kept. Target: <= 5 s.

Run it alone on the machine: the timings are wall times.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TASKS = ("acrobot", "lunarlander", "halfcheetah", "ant", "humanoid", "humanoidstandup")
MODELS = ("ppo", "node-rk4")
COUNTS = (2_000, 20_000, 50_000, 100_000, 200_000)
TARGET_S = 5.0


def committed_returns(results: Path) -> dict:
    """model -> runs x tasks of final returns, and each task's random-policy return."""
    returns = {model: [] for model in MODELS}
    floors = []
    for task in TASKS:
        with (results / task / "table.csv").open(newline="") as stream:
            rows = {row["model"]: row for row in csv.DictReader(stream)}
        for model in MODELS:
            returns[model].append([float(v) for v in rows[model]["final_return_by_seed"].split()])
        floors.append(json.loads((results / task / "random_policy.json").read_text())["measurements"][0]["mean_return"])
    return {model: np.array(columns).T for model, columns in returns.items()}, np.array(floors)


def printed_endpoints(returns: dict, floors: np.ndarray, seed: int, resamples: int) -> list[str]:
    """Every interval endpoint compare prints for these runs, as printed, with resampling seed ``seed``."""
    from node_rl.compare import reliable, stats
    from node_rl.compare.aggregates import show_score_bound
    reliable.SEED = seed
    texts = []
    with stats.using_resamples(resamples):
        for task in range(floors.size):
            for model in MODELS:
                column = returns[model][:, task]
                two, three = "{:.2f}".format, "{:.3f}".format  # as table.md prints them
                estimates = [(stats.bootstrap_mean(column, seed=seed), two), (reliable.iqm(column), two)]
                if model != MODELS[0]:
                    baseline = returns[MODELS[0]][:, task]
                    estimates += [(reliable.probability_of_improvement(column, baseline), two),
                                  (stats.delta_norm(column, baseline, seed=seed), three)]
                texts += [f"{show(e.low)} {show(e.high)}" for e, show in estimates]
        best = np.max([r.max(axis=0) for r in returns.values()], axis=0)
        normalized = {model: (r - floors) / (best - floors) for model, r in returns.items()}
        for model in MODELS:
            estimates = list(reliable.aggregates(normalized[model]).values())
            if model != MODELS[0]:
                estimates.append(reliable.probability_of_improvement(normalized[model], normalized[MODELS[0]]))
            texts += [f"{show_score_bound(e.low)} {show_score_bound(e.high)}" for e in estimates]
    return texts


def _widest_spread(sets) -> int:
    """The largest difference, in units of the last printed digit, of one endpoint between two seeds."""
    widest = 0
    for i in range(len(sets[0])):
        for position in range(2):  # low, high
            texts = [texts_of_seed[i].split()[position] for texts_of_seed in sets]
            digits = len(texts[0].partition(".")[2])
            values = [round(float(text) * 10 ** digits) for text in texts]
            widest = max(widest, max(values) - min(values))
    return widest


def stability(results: Path, seeds: int) -> None:
    returns, floors = committed_returns(results)
    print(f"1. printed interval endpoints that change with the resampling seed ({seeds} seeds), on {results}:")
    print(f"{'resamples':>10s} {'changed':>9s} {'of':>4s} {'most (last digits)':>19s} {'s per set':>10s}")
    for count in COUNTS:
        start = time.perf_counter()
        sets = [printed_endpoints(returns, floors, seed, count) for seed in range(seeds)]
        seconds = (time.perf_counter() - start) / seeds
        changed = sum(len({texts[i] for texts in sets}) > 1 for i in range(len(sets[0])))
        print(f"{count:>10,} {changed:>9d} {len(sets[0]):>4d} {_widest_spread(sets):>19d} {seconds:>10.2f}")
    from node_rl.compare import reliable
    reliable.SEED = 0


def _compare(*args) -> float:
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "node_rl.compare", *map(str, args)], capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"python -m node_rl.compare {' '.join(map(str, args))} failed:\n{done.stderr}")
    return time.perf_counter() - start


def tabulation(rounds: int) -> bool:
    from node_rl.compare.reliable import CACHE_FILE as FILE
    with tempfile.TemporaryDirectory(prefix="bootstrap-bench-") as scratch:
        grid, out = Path(scratch) / "grid", Path(scratch) / "tables"
        _compare("--env-id", "CartPole-v1", "--models", "ppo", "--seeds", "1", "2", "--total-timesteps", "2048",
                 "--out", grid, "--no-progress")
        _compare("--runs", grid, "--out", out)  # warms the random-policy and evaluation caches
        cold, warm = [], []
        for _ in range(rounds):
            (out / FILE).unlink()
            cold.append(_compare("--runs", grid, "--out", out))
            warm.append(_compare("--runs", grid, "--out", out))
    print("\n2. compare --runs on two finished tiny runs (random policy and evaluations cached), best of "
          f"{rounds}:")
    print(f"   every interval computed: {min(cold):.2f} s; from the bootstrap cache: {min(warm):.2f} s "
          f"(target <= {TARGET_S:.0f} s: {'met' if min(cold) <= TARGET_S else 'MISSED'})")
    return min(cold) <= TARGET_S


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", default="docs/results", help="the committed results [default: docs/results]")
    parser.add_argument("--seeds", type=int, default=10, help="resampling seeds compared [default: 10]")
    parser.add_argument("--rounds", type=int, default=3, help="timed calls of each kind [default: 3]")
    args = parser.parse_args(argv)
    print(f"machine: {os.cpu_count()} cores; run alone")
    stability(Path(args.results), args.seeds)
    return 0 if tabulation(args.rounds) else 1


if __name__ == "__main__":
    raise SystemExit(main())
