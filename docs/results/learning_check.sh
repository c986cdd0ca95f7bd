#!/bin/bash
# The speed work keeps the learning behaviour (issue 13): trains HalfCheetah-v5 (100,000 steps) and
# Acrobot-v1 (100,352 steps, Table 1's budget) with the mlp and node-rk4 torsos, seeds 1 2 3, once as
# the trainer runs by default and once with --compile, and prints each run's final return (the mean
# over its last 100 episodes) with the mean of each group. Where Table 1 has the run at the same budget
# (Acrobot-v1, under results/table1), it prints that run's return beside ours, and whether Table 1's
# machine and versions are this one's: only then can the default trainer give the same bits (another CPU
# or MuJoCo gives others: docs/results.md, "Same seed, other bits"). It asserts nothing.
# About 20 minutes on 2 cores. Run from the repository root, in the project's environment; OUT defaults to
# runs/learning-check.
set -euo pipefail
OUT=${1:-runs/learning-check}
for env_id in HalfCheetah-v5 Acrobot-v1; do
  steps=100000
  [ "$env_id" = Acrobot-v1 ] && steps=100352
  for policy in mlp node; do
    for seed in 1 2 3; do
      for mode in default compile; do
        dir="$OUT/$env_id/$policy-$mode/seed-$seed"
        [ -f "$dir/summary.json" ] && grep -q '"status": "finished"' "$dir/summary.json" && continue
        rm -rf "$dir"
        mkdir -p "$(dirname "$dir")"
        flags=()
        [ "$mode" = compile ] && flags=(--compile)
        python -m node_rl.ppo --env-id "$env_id" --policy "$policy" --seed "$seed" --total-timesteps "$steps" \
          --run-dir "$dir" --no-progress "${flags[@]}" > "$dir.log" 2>&1 || { echo "failed: see $dir.log"; exit 1; }
      done
    done
  done
done
python - "$OUT" <<'PY'
import json, statistics, sys
from pathlib import Path

from node_rl.ppo import provenance

out, table1 = Path(sys.argv[1]), Path("results/table1")
print(f"{'env':<15} {'torso':<5} {'mode':<8} {'seed 1':>9} {'seed 2':>9} {'seed 3':>9} {'mean':>9}   Table 1")
for env in ("HalfCheetah-v5", "Acrobot-v1"):
    for policy, model in (("mlp", "ppo"), ("node", "node-rk4")):
        for mode in ("default", "compile"):
            runs = [json.loads((out / env / f"{policy}-{mode}" / f"seed-{seed}" / "summary.json").read_text())
                    for seed in (1, 2, 3)]
            returns = [run["final_return"] for run in runs]
            reference = [table1 / env / model / f"seed-{seed}" / "summary.json" for seed in (1, 2, 3)]
            committed = [json.loads(p.read_text()) for p in reference if p.is_file()]
            same_budget = len(committed) == 3 and all(
                old["total_timesteps"] == new["total_timesteps"] for old, new in zip(committed, runs))
            committed = ("  " + " ".join(f"{old['final_return']:9.2f}" for old in committed)
                         if mode == "default" and same_budget else "")
            print(f"{env:<15} {policy:<5} {mode:<8} " + " ".join(f"{r:9.2f}" for r in returns)
                  + f" {statistics.mean(returns):9.2f}{committed}")
# Whether Table 1's runs came from this machine: the same bits are expected only then.
here = provenance.this_machine()
for run in sorted(table1.glob("Acrobot-v1/*/seed-*")):
    segments = provenance.read(run)
    if segments is None:
        print(f"Table 1: {run} records no machine (trained before provenance was recorded): the same bits are "
              "expected only on its own machine and versions, which are unknown")
        break
    found = provenance.differences(segments[-1]["machine"], here)
    print(f"Table 1: {run} " + (f"was trained elsewhere: {'; '.join(found)}" if found else "was trained on this "
                                "machine and versions: its returns should repeat to the digit"))
PY
