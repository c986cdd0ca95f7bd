#!/bin/bash
# The paper-budget grid (issue 26): Humanoid-v5 and HalfCheetah-v5 at 15M steps, ppo and node-rk4, seeds 1 2 3,
# trained from a git worktree pinned at one commit, in its own environment, into results/paper-budget of this
# checkout. Run from the repository root.
#
#   bash docs/results/paper_budget.sh start    # make the worktree and its venv if missing; train in the background
#   bash docs/results/paper_budget.sh stop     # SIGTERM: every run checkpoints after its current update
#   bash docs/results/paper_budget.sh record   # add each run's episode-record chunk (commit these, not events)
#   bash docs/results/paper_budget.sh snapshot # while it trains: pause it, record, stage its files, go on; then commit
#   bash docs/results/paper_budget.sh status   # the grid's last progress lines
#   bash docs/results/paper_budget.sh progress # each run's steps (its checkpoint's), its record's last 100 episodes, the total
#   bash docs/results/paper_budget.sh reading ENV [SEED]  # one seed's milestones and plots, from the record
#   bash docs/results/paper_budget.sh section [--partial]  # the whole section, every seed, once all 12 have finished
#
# start resumes what is there: finished runs are read, stopped ones resumed, from the same pinned commit.
# The first start records the commit in results/paper-budget/pinned-commit and the venv's packages in
# results/paper-budget/frozen-requirements.txt (commit both); a later start, on any machine, takes the commit
# from there and builds its venv to the same versions, so that only the CPU can make a segment's bits differ.
# No run trains with --compile: three measurements of its saving gave 20%, 7% and -2% (docs/results.md),
# below the 15% that would have made it worth a setting of its own.
# The order is the issue's: seed 1 of the four cells first (Humanoid before HalfCheetah), then seeds 2 and 3. Two
# lanes (docs/results/paper_budget_lane.sh), one per core, each take the next run in that order that no lane has
# taken, as one compare command, so that both cores train to the end.
set -euo pipefail
REPO=$(pwd)
OUT="$REPO/results/paper-budget"
PIN_FILE="$OUT/pinned-commit"
FROZEN="$OUT/frozen-requirements.txt"
# the commit docs/results.md names, "At the paper's budget": the recorded one, else PAPER_BUDGET_COMMIT
PIN=$(cat "$PIN_FILE" 2>/dev/null || echo "${PAPER_BUDGET_COMMIT:-}")
WORKTREE=${PAPER_BUDGET_WORKTREE:-$REPO/../paper-budget-worktree}
VENV="$WORKTREE/.venv"
PID_FILE="$OUT/grid.pid"
LOG="$OUT/grid.log"

CLAIMS="$OUT/grid.claims"  # the lanes' claims on runs, since the last start
LANES=2

running() {  # a lane of the last start is still running (a pid of grid.pid that is a lane's, not one reused since)
  [ -f "$PID_FILE" ] || return 1
  while read -r pid; do
    ps -ww -o args= -p "$pid" 2>/dev/null | grep -q paper_budget_lane.sh && return 0  # -ww: not cut at $COLUMNS
  done < "$PID_FILE"
  return 1
}

case "${1:-}" in
  start)
    if running; then
      echo "the grid is running (pids $(tr '\n' ' ' < "$PID_FILE"))"; exit 1
    fi
    [ -n "$PIN" ] || { echo "set PAPER_BUDGET_COMMIT to the grid's pinned commit (first start only)"; exit 2; }
    mkdir -p "$OUT"
    [ -f "$PIN_FILE" ] || git rev-parse "$PIN" > "$PIN_FILE"
    [ -d "$WORKTREE" ] || git worktree add --detach "$WORKTREE" "$PIN"
    [ "$(git -C "$WORKTREE" rev-parse HEAD)" = "$(git rev-parse "$PIN")" ] \
      || { echo "$WORKTREE is not at the pinned commit $PIN"; exit 1; }
    if [ ! -x "$VENV/bin/python" ]; then
      { python3 -m venv "$VENV"
        "$VENV/bin/pip" install -q torch==2.13.0
        if [ -f "$FROZEN" ]; then
          "$VENV/bin/pip" install -q -e "$WORKTREE" -c "$FROZEN"
        else
          "$VENV/bin/pip" install -q -e "$WORKTREE"
          "$VENV/bin/pip" freeze --exclude-editable > "$FROZEN"
        fi; } > "$WORKTREE/venv.log" 2>&1 || { echo "building $VENV failed: see $WORKTREE/venv.log"; exit 1; }
    fi
    finished=$({ grep -ls '"status": "finished"' "$OUT"/*/*/seed-*/summary.json || true; } | wc -l)
    [ "$finished" -lt 12 ] || { echo "all 12 runs have finished"; exit 0; }
    rm -rf "$CLAIMS" && mkdir -p "$CLAIMS"
    : > "$PID_FILE"
    cd "$WORKTREE"
    # setsid: the lanes outlive this shell. Each runs its compare commands in its own foreground, which stop
    # interrupts (paper_budget_lane.sh says what ends a lane).
    for lane in $(seq "$LANES"); do
      setsid nohup bash "$REPO/docs/results/paper_budget_lane.sh" "$OUT" "$CLAIMS" "$VENV/bin/python" -m \
        node_rl.compare --total-timesteps 15000000 --jobs 2 --out "$OUT" --no-eval >> "$LOG" 2>&1 &
      echo $! >> "$PID_FILE"
    done
    echo "training $((12 - finished)) runs in $LANES lanes from $(git -C "$WORKTREE" rev-parse --short HEAD)" \
      "(pids $(tr '\n' ' ' < "$PID_FILE")); log: $LOG"
    ;;
  stop)
    running || { echo "the grid is not running"; rm -f "$PID_FILE"; exit 1; }
    touch "$CLAIMS/STOP"  # a lane takes no further run
    # SIGTERM, as a scheduler would send it, to each lane's compare driver once: one that is training asks its
    # worker to checkpoint after the current update; one that is starting up, or reporting on a finished run, has
    # nothing to save and ends (a SIGINT would be lost there: a background job starts with SIGINT ignored). Until
    # every lane has ended, a driver that starts after the lane checked STOP gets its SIGTERM too.
    signalled=" "
    while running; do
      while read -r pid; do
        for driver in $(pgrep -P "$pid" -f node_rl.compare || true); do
          case "$signalled" in *" $driver "*) continue ;; esac
          kill -TERM "$driver" 2>/dev/null || true
          signalled="$signalled$driver "
        done
      done < "$PID_FILE"
      sleep 2
    done
    rm -f "$PID_FILE"
    tail -n 3 "$LOG"
    ;;
  record)
    python -m node_rl.compare.record "$OUT"
    ;;
  snapshot)
    # What a session has trained survives only once committed, and stop-record-start costs each run its restart.
    # So the lanes are paused instead (SIGSTOP to each lane's process group: its lane, driver and worker), for the
    # few seconds that recording the runs that are behind their record, and staging the grid's files, take; then
    # they go on (SIGCONT) from where they were. Files are written atomically (a temporary file, which git ignores,
    # renamed into place), but a worker paused between its checkpoint and its summary.json (written in that order)
    # would stage a checkpoint ahead of the summary and record: then the lanes go on a moment and are paused again.
    running || { echo "the grid is not running: record, then git add $OUT"; exit 1; }
    lanes() {  # signal each lane's process group; a pid of grid.pid reused since by another process is left alone
      while read -r pid; do
        if ps -ww -o args= -p "$pid" 2>/dev/null | grep -q paper_budget_lane.sh; then
          kill "-$1" -- "-$pid" 2>/dev/null || true
        fi
      done < "$PID_FILE"
      return 0
    }
    trap 'lanes CONT' EXIT  # whatever happens below, the lanes go on
    trap 'exit 130' INT TERM HUP  # by way of the EXIT trap
    for attempt in 1 2 3 4 5; do
      lanes STOP
      checked=0
      behind=$(python - "$OUT" "$CLAIMS" <<'PY'
import sys
from pathlib import Path
from node_rl.compare.curve_chunks import recorded_until
from node_rl.compare.worker import checkpoint_step
from node_rl.ppo.run_files import read_json_object

out, claims = Path(sys.argv[1]), Path(sys.argv[2])
training = {claim.name for claim in claims.iterdir()}  # the runs the lanes took since the last start
torn = []
for summary_path in sorted(out.glob("*/*/seed-*/summary.json")):
    folder, summary = summary_path.parent, read_json_object(summary_path)
    steps = summary.get("total_timesteps")
    claim = f"{folder.parent.parent.name}-{folder.parent.name}-{folder.name}"
    if claim in training and summary.get("status") == "running" and checkpoint_step(folder) != steps:
        torn.append(str(folder))  # paused between its checkpoint and its summary.json
    elif isinstance(steps, int) and recorded_until(folder, "updates") < steps:
        print(folder)  # trained past its record
if torn:
    sys.stderr.write(f"paused between its checkpoint and its summary.json: {', '.join(torn)}\n")
sys.exit(3 if torn else 0)
PY
      ) || checked=$?
      [ "$checked" -eq 3 ] || break
      lanes CONT
      [ "$attempt" -lt 5 ] || { echo "a run was between its checkpoint and its summary.json at each of 5 pauses"; exit 1; }
      sleep 3
    done
    [ "$checked" -eq 0 ] || exit "$checked"  # the check failed for a reason of its own, on stderr
    if [ -n "$behind" ]; then
      mapfile -t folders <<< "$behind"
      python -m node_rl.compare.record "${folders[@]}"
    fi
    git add -- "$OUT"
    lanes CONT
    trap - EXIT
    # A running run's record can stop short of its checkpoint by what TensorBoard has not yet written out (it
    # writes its events every two minutes); the next record adds it, from this machine's events.
    echo "staged $OUT ($(git diff --cached --name-only -- "$OUT" | wc -l) files): commit them; the grid trains on"
    ;;
  status)  # the runs' last events, then each lane's last progress line (one run each; progress gives the grid's total)
    grep -E ": (started|resumed|finished|failed|stopped)" "$LOG" | tail -n 6
    grep -E "^grid:" "$LOG" | tail -n "$LANES"
    ;;
  progress)  # each run's steps, the last 100 episodes its record holds, and the machines that trained it: the
    # figures of docs/results.md's status line
    python - "$OUT" <<'PY'
import sys
from pathlib import Path
from node_rl.compare import machines
from node_rl.compare.curve_chunks import recorded
from node_rl.compare.worker import checkpoint_step

out, budget, done, started = Path(sys.argv[1]), 14_999_552, 0, []  # 15M steps as whole updates of 2,048
for env in ("Humanoid-v5", "HalfCheetah-v5"):
    for model in ("ppo", "node-rk4"):
        for seed in (1, 2, 3):
            folder = out / env / model / f"seed-{seed}"
            if folder.is_dir():
                started.append(machines.RunMachines.of(folder, f"{env} {model} seed {seed}"))
            steps = checkpoint_step(folder) or 0
            done += steps
            line = f"{env:<15} {model:<9} seed {seed}: {steps:>10,} of {budget:,} steps"
            episodes = recorded(folder) if folder.is_dir() else []
            if len(episodes):  # (step, return, length) rows in step order, from the committed chunks
                last = episodes[-100:]
                line += (f"; its record to step {int(last[-1, 0]):,}, last 100 episodes: return "
                         f"{last[:, 1].mean():,.1f}, length {last[:, 2].mean():,.1f}")
            print(line)
if started:  # the same seed gives other bits on another CPU: which machines trained the runs, as compare says it
    print(machines.markdown(started), end="")
print(f"grid: {done:,} of {12 * budget:,} steps ({100 * done / (12 * budget):.1f}%)")
PY
    ;;
  reading)  # the one-seed reading of docs/results.md: plots into docs/results/paper-budget, Markdown on stdout
    python docs/results/paper_budget_reading.py "${2:?name the environment: Humanoid-v5 or HalfCheetah-v5}" \
      --seed "${3:-1}"
    ;;
  section)  # the whole section of docs/results.md: tables and plots into docs/results/paper-budget
    shift
    python docs/results/paper_budget_section.py "$@"
    ;;
  *)
    sed -n '2,/^set -euo pipefail/p' "$0" | sed '$d'; exit 2
    ;;
esac
