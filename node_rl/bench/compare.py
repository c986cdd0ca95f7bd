"""Grid launch benchmark: ``python -m node_rl.bench compare`` (needs the ``ray`` extra for its last mode).

One grid, 4 Acrobot-v1 runs (ppo and node-rk4, seeds 1 and 2) of 20,480 steps each, trained by
``python -m node_rl.compare`` three ways, one after another in one run of this script: ``--jobs 1``
(one run after another), ``--jobs 2`` (two worker processes) and ``--ray local`` (a Ray instance
started here, which takes every core: 2 on the 2-core machine the targets are for). Each mode's wall
time is the whole command's, start-up included; with ``--rounds N`` the modes are interleaved N times
and each ratio is the median over rounds of the ratio within a round. Targets: ``--jobs 2`` / ``--jobs 1``
<= 0.6, ``--ray local`` / ``--jobs 2`` <= 1.15. The runs' final returns are checked to be the same in
every mode. Exits non-zero when a target is missed or a result differs.

Run it alone: anything else on the machine's cores changes the parallel modes' times the most.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MODELS, SEEDS, STEPS = ("ppo", "node-rk4"), (1, 2), 20_480
MODES = {"jobs 1": ["--jobs", "1"], "jobs 2": ["--jobs", "2"], "ray local": ["--ray", "local"]}
TARGETS = {("jobs 2", "jobs 1"): 0.6, ("ray local", "jobs 2"): 1.15}


def grid_command(out: Path, mode_flags) -> list[str]:
    return [sys.executable, "-m", "node_rl.compare", "--env-id", "Acrobot-v1", "--models", *MODELS,
            "--seeds", *map(str, SEEDS), "--total-timesteps", str(STEPS), "--no-eval", "--no-progress",
            "--out", str(out), *mode_flags]


def timed_grid(out: Path, mode_flags) -> tuple[float, dict]:
    """Wall seconds of one grid command, and its runs' final returns."""
    start = time.perf_counter()
    done = subprocess.run(grid_command(out, mode_flags), capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(grid_command(out, mode_flags))} failed ({done.returncode}):\n{done.stderr}")
    returns = {}
    for model in MODELS:
        for seed in SEEDS:
            summary = json.loads((out / "Acrobot-v1" / model / f"seed-{seed}" / "summary.json").read_text())
            returns[f"{model} seed {seed}"] = summary["final_return"]
    return seconds, returns


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=1, help="interleaved rounds of the three modes [default: 1]")
    parser.add_argument("--no-ray", action="store_true", help="leave out the Ray mode")
    args = parser.parse_args(argv)
    modes = {name: flags for name, flags in MODES.items() if not (args.no_ray and name == "ray local")}
    seconds = {name: [] for name in modes}
    results = {}
    print(f"machine: {platform.machine()} {platform.system()}, {os.cpu_count()} cores, python "
          f"{platform.python_version()}")
    print(f"grid: Acrobot-v1 x {' '.join(MODELS)} x seeds {' '.join(map(str, SEEDS))}, {STEPS:,} steps per run")
    with tempfile.TemporaryDirectory(prefix="compare-bench-") as scratch:
        for round_index in range(args.rounds):
            for name, flags in modes.items():
                wall, returns = timed_grid(Path(scratch) / f"{name.replace(' ', '-')}-{round_index}", flags)
                seconds[name].append(wall)
                results.setdefault(name, returns)
                print(f"round {round_index + 1}: {name:9s} {wall:7.1f} s", flush=True)
    print(f"\n{'mode':10s} {'wall s (median)':>16s}")
    for name, walls in seconds.items():
        print(f"{name:10s} {statistics.median(walls):16.1f}")
    ok = True
    print(f"\n{'ratio':24s} {'measured':>9s} {'target':>8s}  met")
    for (mode, baseline), target in TARGETS.items():
        if mode not in seconds:
            continue
        ratio = statistics.median(a / b for a, b in zip(seconds[mode], seconds[baseline]))
        met = ratio <= target
        ok &= met
        print(f"{mode + ' / ' + baseline:24s} {ratio:9.3f} {'<= ' + format(target, 'g'):>8s}  {'yes' if met else 'NO'}")
    reference = results["jobs 1"]
    same = all(returns == reference for returns in results.values())
    print(f"\nfinal returns the same in every mode: {'yes' if same else 'NO'} "
          f"({', '.join(f'{run} {value:.2f}' for run, value in reference.items())})")
    return 0 if ok and same else 1


if __name__ == "__main__":
    raise SystemExit(main())
