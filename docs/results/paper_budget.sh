#!/bin/bash
# The paper-budget grid (issue 26): Humanoid-v5 and HalfCheetah-v5 at 15M steps, ppo and node-rk4, seeds 1 2 3,
# trained from a git worktree pinned at one commit, in its own environment, into results/paper-budget of this
# checkout. Run from the repository root.
#
#   bash docs/results/paper_budget.sh start    # make the worktree and its venv if missing; train in the background
#   bash docs/results/paper_budget.sh stop     # SIGINT: every run checkpoints after its current update
#   bash docs/results/paper_budget.sh record   # add each run's episode-record chunk (commit these, not events)
#   bash docs/results/paper_budget.sh status   # the grid's last progress lines
#
# start resumes what is there: finished runs are read, stopped ones resumed, from the same pinned commit.
# The order is the issue's: seed 1 of the four cells first (Humanoid before HalfCheetah), then seeds 2 and 3,
# so the command is run once per seed stage (start trains the first stage not yet finished).
set -euo pipefail
PIN=${PAPER_BUDGET_COMMIT:-}  # the commit docs/results.md names, "At the paper's budget"
REPO=$(pwd)
OUT="$REPO/results/paper-budget"
WORKTREE=${PAPER_BUDGET_WORKTREE:-$REPO/../paper-budget-worktree}
VENV="$WORKTREE/.venv"
PID_FILE="$OUT/grid.pid"
LOG="$OUT/grid.log"

stage_done() {  # stage_done SEED: every cell of that seed has finished
  for cell in Humanoid-v5/ppo Humanoid-v5/node-rk4 HalfCheetah-v5/ppo HalfCheetah-v5/node-rk4; do
    grep -qs '"status": "finished"' "$OUT/${cell%/*}/${cell#*/}/seed-$1/summary.json" || return 1
  done
}

case "${1:-}" in
  start)
    if [ -f "$PID_FILE" ] && kill -0 "$(cat "$PID_FILE")" 2>/dev/null; then
      echo "the grid is running (pid $(cat "$PID_FILE"))"; exit 1
    fi
    [ -n "$PIN" ] || { echo "set PAPER_BUDGET_COMMIT to the grid's pinned commit"; exit 2; }
    [ -d "$WORKTREE" ] || git worktree add --detach "$WORKTREE" "$PIN"
    [ "$(git -C "$WORKTREE" rev-parse HEAD)" = "$(git rev-parse "$PIN")" ] \
      || { echo "$WORKTREE is not at the pinned commit $PIN"; exit 1; }
    if [ ! -x "$VENV/bin/python" ]; then
      { python3 -m venv "$VENV"
        "$VENV/bin/pip" install -q torch==2.13.0
        "$VENV/bin/pip" install -q -e "$WORKTREE"; } > "$WORKTREE/venv.log" 2>&1
    fi
    seeds=""
    for seed in 1 2 3; do stage_done "$seed" || { seeds="$seed"; break; }; done
    [ -n "$seeds" ] || { echo "all 12 runs have finished"; exit 0; }
    [ "$seeds" = 1 ] || seeds="2 3"  # after the one-seed answer, the remaining seeds together
    mkdir -p "$OUT"
    cd "$WORKTREE"
    # setsid: the grid outlives this shell; stop sends SIGINT to the driver, which stops its workers cleanly
    setsid nohup "$VENV/bin/python" -m node_rl.compare --env-id Humanoid-v5 HalfCheetah-v5 --models ppo node-rk4 \
      --seeds $seeds --total-timesteps 15000000 --jobs 2 --out "$OUT" --no-eval >> "$LOG" 2>&1 &
    echo $! > "$PID_FILE"
    echo "training seeds $seeds from $(git -C "$WORKTREE" rev-parse --short HEAD) (pid $!); log: $LOG"
    ;;
  stop)
    pid=$(cat "$PID_FILE")
    kill -INT "$pid"
    while kill -0 "$pid" 2>/dev/null; do sleep 2; done
    rm -f "$PID_FILE"
    tail -n 3 "$LOG"
    ;;
  record)
    python -m node_rl.compare.record "$OUT"
    ;;
  status)
    grep -E "^grid:|: (started|resumed|finished|failed)" "$LOG" | tail -n 8
    ;;
  *)
    sed -n 2,13p "$0"; exit 2
    ;;
esac
