#!/usr/bin/env bash
# Reproduce policies/bridge-xarm7: bridge-teleport fine-tuned for the xArm7.
#
# Configuration: policies/bridge-xarm7/policy.json, training.config and training.lineage. The
# fine-tune runs on the clearance low level (teleport physics, but a target that sinks a block
# into a neighbour is repaired to the nearest clear pose, as the arm's planner does, or refused),
# with the 10 N release push, PPG + PMR + inverse dynamics, 32 envs x 120 steps per iteration
# (3,840 env steps), two rollout workers and one learner thread. Five stages, each starting from
# the last iteration of the one before (1,808,640 env steps in all, about 4 h on 2 CPU cores):
#   1  from INIT, strict targets, N = 3/5/7 with the curriculum, scripted restarts 0.3 and
#      behaviour cloning 0.2 on 3,000 builds                                    20 iterations
#   2  headline tasks only (N = 7, hard gaps), target repair, cloning 0.5        20 iterations
#   3  plus a refusal penalty of 0.03; from iteration 163 also a reach penalty  200 iterations
#   4  the same settings (where the shipped line moved from 64 to 127 bins)      80 iterations
#   5  the same settings                                                        151 iterations
# The shipped weights are stage 5's iteration 151. It was chosen among that stage's checkpoints of
# iterations 100-200 on `cell eval --low-level clearance --episodes 256 --seed 5` (a held-out
# selection set, never the headline); this script stops at 151 directly, and SCAN=1 repeats the
# choice instead (every 10 iterations from 100 to 200, then the best on that set).
#
# What a rerun does not match: the shipped stages ran with a 1 cm sideways / 2 cm up repair (the
# code now repairs within 3 cm / 3 cm; `cell train` has no flag for the radius) and a release push
# held twice as long as the reference's (the code now applies the reference's impulse); every
# stage here already has the 127-bin grid and the roll tie-break for upright blocks. Seeds fix
# the task draws, not the outcome: compare the final readings with docs/results.md.
#
# Usage (from anywhere): recipes/bridge-xarm7.sh
#   INIT=dir   starting policy (default policies/bridge-teleport; recipes/bridge-teleport.sh makes one)
#   RUN=name   prefix of the run folders under runs/ (default bridge-xarm7-rerun: -s1 ... -s5)
#   OUT=dir    policy folder to write (default policies/bridge-xarm7-rerun; never the shipped one)
#   SCAN=1     choose stage 5's iteration on the seed-5 selection set instead of taking 151
# Running the script again skips the stages already done and resumes the one in progress.
set -euo pipefail
cd "$(dirname "$0")/.."

INIT=${INIT:-policies/bridge-teleport}
RUN=${RUN:-bridge-xarm7-rerun}
OUT=${OUT:-policies/bridge-xarm7-rerun}
SCAN=${SCAN:-0}
WORK=runs/$RUN-stages            # each stage's last iteration as a policy folder
CELL=bin/cell
[ "$OUT" != policies/bridge-xarm7 ] || { echo "OUT must not be the shipped policy" >&2; exit 2; }

# settings every stage shares (training.config of the card)
COMMON=(--low-level clearance --release-force 10 --envs 32 --steps-per-iter 120 --minibatch 2048
        --pmr td --block reference --width 64 --heads 1 --lr 2.5e-4 --seed 0 --eval-every 10
        --demo-resets 0.3 --demo-tasks 3000)
HEADLINE=(--blocks-choices 7 --gap-hard --workers 2 --threads 1 --eval-episodes 64)

steps_done() {   # env steps in a run's checkpoint, 0 if none
    .venv/bin/python - "$1" <<'PY' 2>/dev/null || echo 0
import json, sys
print(json.load(open(f"runs/{sys.argv[1]}/checkpoint/trainer.json"))["env_steps"])
PY
}

# stage N: train run RUN-sN from policy FROM up to STEPS env steps, then keep its last iteration
stage() {
    local n=$1 from=$2 steps=$3; shift 3
    local run=$RUN-s$n
    [ -f "$WORK/s$n/policy.json" ] && return 0
    local done; done=$(steps_done "$run")
    if [ "$done" -eq 0 ]; then
        "$CELL" train --run "$run" --init "$from" --steps "$steps" "${COMMON[@]}" "$@" \
            --export "$WORK/s$n-best"
    elif [ "$done" -lt "$steps" ]; then
        "$CELL" train --resume "$run" --steps "$steps" --export "$WORK/s$n-best"
    fi
    .venv/bin/python -m cell.bench.checkpoint_policy "runs/$run/checkpoint" "$WORK/s$n" --run "$run"
}

"$CELL" --help > /dev/null          # first use sets up .venv
mkdir -p "$WORK"

# 1: from the teleport policy, strict targets (no repair), N = 3/5/7, one rollout worker
stage 1 "$INIT" 76800 --strict-targets --demo-bc 0.2 --workers 1 --threads 1 --eval-episodes 32

# 2: headline tasks only, target repair on, stronger cloning
stage 2 "$WORK/s1" 76800 "${HEADLINE[@]}" --demo-bc 0.5

# 3: refusal penalty for iterations 1-162, then the reach penalty as well, to iteration 200
if [ ! -f "$WORK/s3/policy.json" ]; then
    if [ "$(steps_done "$RUN-s3")" -lt 622080 ]; then
        stage 3 "$WORK/s2" 622080 "${HEADLINE[@]}" --demo-bc 0.5 --refusal-penalty 0.03
        rm -rf "$WORK/s3"
    fi
    "$CELL" train --resume "$RUN-s3" --steps 768000 --reach-penalty 0.03 --export "$WORK/s3-best"
    .venv/bin/python -m cell.bench.checkpoint_policy "runs/$RUN-s3/checkpoint" "$WORK/s3" --run "$RUN-s3"
fi

# 4 and 5: the final settings (training.config of the card)
FINAL=("${HEADLINE[@]}" --demo-bc 0.5 --refusal-penalty 0.03 --reach-penalty 0.03)
stage 4 "$WORK/s3" 307200 "${FINAL[@]}"

if [ "$SCAN" = 1 ]; then
    # stage 5 in steps of 10 iterations from 100 to 200, each read on the selection set
    best=""; best_rate=-1
    for it in 100 110 120 130 140 150 160 170 180 190 200; do
        if [ ! -f "$WORK/s5-it$it/eval-clearance-seed5.json" ]; then
            rm -rf "$WORK/s5" "$WORK/s5-it$it"
            stage 5 "$WORK/s4" $((it * 3840)) "${FINAL[@]}"
            mv "$WORK/s5" "$WORK/s5-it$it"
            "$CELL" eval --policy "$WORK/s5-it$it" --low-level clearance --episodes 256 --seed 5 --blocks 7 \
                --report "$WORK/s5-it$it/eval-clearance-seed5.json"
        fi
        rate=$(.venv/bin/python -c "import json,sys; print(json.load(open(sys.argv[1]))['success_rate'])" \
            "$WORK/s5-it$it/eval-clearance-seed5.json")
        if .venv/bin/python -c "import sys; sys.exit(not float(sys.argv[1]) > float(sys.argv[2]))" "$rate" "$best_rate"; then
            best=$WORK/s5-it$it; best_rate=$rate
        fi
    done
    echo "stage 5: $best reads $best_rate on the selection set"
    rm -rf "$OUT"; cp -r "$best" "$OUT"
else
    stage 5 "$WORK/s4" 579840 "${FINAL[@]}"     # iteration 151
    rm -rf "$OUT"; cp -r "$WORK/s5" "$OUT"
fi
"$CELL" plot "$RUN-s5" --out "$OUT/curves.png"

# the readings of docs/results.md, on the same tasks as the shipped reports (same seeds)
"$CELL" eval --policy "$OUT" --low-level clearance --episodes 1024 --seed 6 --blocks 7 \
    --report "$OUT/eval-clearance-seed6.json"
"$CELL" eval --policy "$OUT" --low-level motion --episodes 128 --seed 0 --blocks 7 \
    --report "$OUT/eval-motion-headline.json"
.venv/bin/python -m cell.bench.paired docs/reports/bridge-xarm7--motion-headline.json "$OUT/eval-motion-headline.json"
