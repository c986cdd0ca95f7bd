#!/bin/bash
# Same seed, other bits (docs/results.md): what a MuJoCo release and a CPU change in a run's numbers.
# 1. Two fresh environments that differ only in mujoco (4.0.1 and 4.1.0, with their mujoco-core and studio
#    packages); in each, HalfCheetah-v5's physics under a fixed action sequence, and PPO (mlp) seed 1 for
#    100,000 steps. Prints the first step where the physics part and each run's final return.
# 2. The default run (Acrobot-v1, node-rk4, seed 1) on this machine, beside the committed results/table1 run.
# About 10 minutes on 2 cores (most of it the two installs). Run from the repository root; WORK defaults to
# a new temporary folder, and is left for inspection.
set -euo pipefail
WORK=${1:-$(mktemp -d)}
REPO=$(pwd)
for version in 4.0.1 4.1.0; do
  venv="$WORK/venv-mujoco-$version"
  if [ ! -x "$venv/bin/python" ]; then
    { python3 -m venv "$venv"
      "$venv/bin/pip" install -q torch==2.13.0
      "$venv/bin/pip" install -q -e "$REPO"
      "$venv/bin/pip" install -q "mujoco==$version"; } > "$venv.log" 2>&1
  fi
  "$venv/bin/python" - "$WORK/trajectory-$version.npy" 2>> "$venv.log" <<'PY'
import sys
import gymnasium as gym
import numpy as np
env = gym.make("HalfCheetah-v5")
observations = [env.reset(seed=0)[0]]
for action in np.random.default_rng(0).uniform(-1, 1, (1000, 6)):
    observations.append(env.step(action)[0])
np.save(sys.argv[1], np.array(observations))
PY
  run="$WORK/halfcheetah-ppo-1-mujoco-$version"
  [ -f "$run/summary.json" ] || "$venv/bin/python" -m node_rl.ppo --env-id HalfCheetah-v5 --policy mlp --seed 1 \
      --total-timesteps 100000 --run-dir "$run" --no-progress > "$run.log" 2>&1
done
acrobot="$WORK/acrobot-default"
[ -f "$acrobot/summary.json" ] || "$WORK/venv-mujoco-4.1.0/bin/python" -m node_rl.ppo --run-dir "$acrobot" \
    --no-progress > "$acrobot.log" 2>&1
"$WORK/venv-mujoco-4.1.0/bin/python" - "$WORK" <<'PY'
import json, sys
from pathlib import Path
import numpy as np
import torch
work = Path(sys.argv[1])
old, new = (np.load(work / f"trajectory-{v}.npy") for v in ("4.0.1", "4.1.0"))
gap = np.abs(old - new).max(axis=1)
first = int(np.nonzero(gap)[0][0]) if gap.any() else None
print(f"HalfCheetah-v5 physics, mujoco 4.0.1 against 4.1.0, same actions: first difference at step {first} "
      f"({gap[first]:.3g}); at step 10 {gap[10]:.3g}, 50 {gap[50]:.3g}, 100 {gap[100]:.3g}; largest {gap.max():.3g}")
runs = {v: work / f"halfcheetah-ppo-1-mujoco-{v}" for v in ("4.0.1", "4.1.0")}
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
for version, run in runs.items():
    events = EventAccumulator(str(run), size_guidance={"scalars": 0})
    events.Reload()
    first_episode = events.Scalars("charts/episodic_return")[0].value
    print(f"HalfCheetah-v5 ppo seed 1, 100k steps, mujoco {version}: final return "
          f"{json.loads((run / 'summary.json').read_text())['final_return']!r}; first episode {first_episode:.2f}")
models = [torch.load(run / "checkpoint.pt", weights_only=True)["model"] for run in runs.values()]
same = sum(torch.equal(models[0][k], models[1][k]) for k in models[0])
print(f"  model tensors equal between the two: {same} of {len(models[0])}")
here = json.loads((work / "acrobot-default" / "summary.json").read_text())["final_return"]
committed = json.loads(Path("results/table1/Acrobot-v1/node-rk4/seed-1/summary.json").read_text())["final_return"]
machine = json.loads((work / "acrobot-default" / "provenance.json").read_text())["segments"][0]["machine"]
print(f"Acrobot-v1 node-rk4 seed 1 (the default run) here ({machine['cpu']}, {machine['cpu_capability']}): "
      f"{here:.2f}; committed in results/table1: {committed:.2f}")
PY
