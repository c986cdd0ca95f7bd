#!/bin/bash
# Issue 26's speed question: the SPS of each cell of the paper-budget grid (Humanoid-v5 and HalfCheetah-v5,
# ppo and node-rk4, seed 1) for 20,480 steps, as the trainer runs by default and with --compile, one run at a
# time. Prints each run's SPS over the whole run (compiling included) and after its first two updates (the
# steady rate a 15M-step run sees), and the hours the grid's 12 runs of 15M steps would take at the steady
# rate with two runs at once, as the markdown docs/results.md quotes (docs/results/paper_budget_sps.md holds
# the last run's output), and the paper's delta_time per task from the same rates. Run it alone on the machine,
# from the grid's pinned worktree (its `python -m node_rl.ppo` is the pinned code). About 4 minutes on 2 cores.
# OUT defaults to a new temporary folder.
set -euo pipefail
OUT=${1:-$(mktemp -d)}
for env_id in Humanoid-v5 HalfCheetah-v5; do
  for policy in mlp node; do
    for mode in default compile; do
      dir="$OUT/$env_id/$policy-$mode"
      mkdir -p "$OUT/$env_id"
      [ -f "$dir/summary.json" ] && continue
      flags=()
      [ "$mode" = compile ] && flags=(--compile)
      python -m node_rl.ppo --env-id "$env_id" --policy "$policy" --seed 1 --total-timesteps 20480 \
        --run-dir "$dir" --no-progress "${flags[@]}" > "$dir.log" 2>&1 || { echo "failed: see $dir.log"; exit 1; }
    done
  done
done
python - "$OUT" <<'PY'
import json, sys
from pathlib import Path
from node_rl.compare.events import event_series

out = Path(sys.argv[1])
GRID_STEPS, RUNS_AT_ONCE = 15_000_000 * 3, 2  # per cell: 3 seeds
print("| env | torso | default SPS | default steady | compile SPS | compile steady |")
print("|---|---|---:|---:|---:|---:|")
steady_by_mode = {"default": [], "compile": []}
steady_of = {}  # (env, policy, mode) -> steady SPS
for env in ("Humanoid-v5", "HalfCheetah-v5"):
    for policy in ("mlp", "node"):
        cells = []
        for mode in ("default", "compile"):
            run = out / env / f"{policy}-{mode}"
            sps = json.loads((run / "summary.json").read_text())["sps"]
            steps, elapsed = event_series(run, "charts/elapsed_time")
            steady = (steps[-1] - steps[1]) / (elapsed[-1] - elapsed[1])  # after the first two updates
            steady_by_mode[mode].append(steady)
            steady_of[env, policy, mode] = steady
            cells += [f"{sps:,.0f}", f"{steady:,.0f}"]
        print(f"| {env} | {policy} | " + " | ".join(cells) + " |")
print()
for mode, rates in steady_by_mode.items():
    hours = sum(GRID_STEPS / rate for rate in rates) / 3600 / RUNS_AT_ONCE
    print(f"{mode}: the 12 runs at these steady rates, two at a time: {hours:.1f} hours "
          "(two runs at once on 2 cores are each somewhat slower than one alone)")
# The paper's delta_time, (T - T_ppo) / T_ppo for the same steps, is SPS_ppo / SPS_node - 1 at the steady rates.
print()
for env, paper in (("Humanoid-v5", 4.74), ("HalfCheetah-v5", 10.61)):
    for mode in ("default", "compile"):
        delta = steady_of[env, "mlp", mode] / steady_of[env, "node", mode] - 1
        print(f"{env} {mode}: delta_time {delta:+.2f} (the paper: {paper:.2f})")
PY
