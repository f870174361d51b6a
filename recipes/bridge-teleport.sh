#!/usr/bin/env bash
# Reproduce policies/bridge-teleport: the designer pre-trained on the teleport low level.
#
# Configuration: policies/bridge-teleport/policy.json, training.config and training.phases:
# PPG + PMR (TD priority, restart rate 0.5) + inverse dynamics, N drawn from {3, 5, 7} with the
# hard-gap curriculum, 32 envs x 120 steps per iteration (3,840 env steps), lr 2.5e-4, in-run
# evaluation every 10 iterations on 32 hard-gap tasks per N. Three phases:
#   iterations    1-1566  reinforcement learning only
#   iterations 1567-1620  plus restarts from scripted partial bridges (--demo-resets 0.3)
#   iterations 1621-1900  plus behaviour cloning on those builds (--demo-bc 0.2)
# The shipped weights are iteration 1900 (7,296,000 env steps, about 11.7 h on 2 CPU cores).
#
# What a rerun does not match: the shipped run was resumed many times on a code base that changed
# between some of the resumes (its first 1055 iterations recomputed PMR priorities after every
# iteration; its observation had no roll tie-break for upright blocks); this script uses the
# current code throughout. Seeds fix the task draws, not the outcome: compare the final readings
# with docs/results.md rather than expecting the same weights.
#
# Usage (from anywhere): recipes/bridge-teleport.sh
#   RUN=name   run folder under runs/ (default bridge-teleport-rerun)
#   OUT=dir    policy folder to write (default policies/bridge-teleport-rerun; never the shipped one)
# Stop with Ctrl-C (the run stops at the end of its iteration and checkpoints); running the
# script again resumes the phase it was in.
set -euo pipefail
cd "$(dirname "$0")/.."

RUN=${RUN:-bridge-teleport-rerun}
OUT=${OUT:-policies/bridge-teleport-rerun}
CELL=bin/cell
[ "$OUT" != policies/bridge-teleport ] || { echo "OUT must not be the shipped policy" >&2; exit 2; }

# env steps at the end of each phase (iterations x 3,840)
PHASE1_END=6013440     # iteration 1566
PHASE2_END=6220800     # iteration 1620
PHASE3_END=7296000     # iteration 1900

steps_done() {   # env steps in the run's checkpoint, 0 if none
    .venv/bin/python - "$1" <<'PY' 2>/dev/null || echo 0
import json, sys
print(json.load(open(f"runs/{sys.argv[1]}/checkpoint/trainer.json"))["env_steps"])
PY
}

"$CELL" --help > /dev/null          # first use sets up .venv
done_steps=$(steps_done "$RUN")

# phase 1: PPG + PMR + inverse dynamics, curriculum over N = 3, 5, 7
if [ "$done_steps" -eq 0 ]; then
    "$CELL" train --run "$RUN" --steps "$PHASE1_END" \
        --envs 32 --steps-per-iter 120 --minibatch 2048 --pmr td --blocks-choices 3,5,7 \
        --block reference --width 64 --heads 1 --low-level teleport --lr 2.5e-4 --seed 0 \
        --eval-every 10 --eval-episodes 32 --export "$OUT"
elif [ "$done_steps" -lt "$PHASE1_END" ]; then
    "$CELL" train --resume "$RUN" --steps "$PHASE1_END" --export "$OUT"
fi

# phase 2: plus restarts from 3,000 scripted builds (30 % of fresh resets)
if [ "$(steps_done "$RUN")" -lt "$PHASE2_END" ]; then
    "$CELL" train --resume "$RUN" --steps "$PHASE2_END" --demo-resets 0.3 --demo-tasks 3000 --export "$OUT"
fi

# phase 3: plus behaviour cloning on the same builds
if [ "$(steps_done "$RUN")" -lt "$PHASE3_END" ]; then
    "$CELL" train --resume "$RUN" --steps "$PHASE3_END" --demo-resets 0.3 --demo-tasks 3000 --demo-bc 0.2 \
        --export "$OUT"
fi

# OUT holds the best in-run evaluation (as the shipped export); OUT-last the last iteration, 1900
.venv/bin/python -m cell.bench.checkpoint_policy "runs/$RUN/checkpoint" "$OUT-last" --run "$RUN"
"$CELL" plot "$RUN" --out "$OUT/curves.png"

# the readings of docs/results.md, on the same tasks (same seed), for both
for P in "$OUT" "$OUT-last"; do
    "$CELL" eval --policy "$P" --low-level teleport --episodes 128 --seed 0 --blocks 7 \
        --report "$P/eval-teleport-headline.json"
    "$CELL" eval --policy "$P" --low-level motion --episodes 128 --seed 0 --blocks 7 \
        --report "$P/eval-motion-headline.json"
done
.venv/bin/python -m cell.bench.paired docs/reports/bridge-teleport--motion-headline.json "$OUT/eval-motion-headline.json"
