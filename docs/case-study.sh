#!/usr/bin/env bash
# Regenerates every number and figure of docs/case-study.md into docs/case-study/ and the document's generated
# blocks. Chapter "Is it perception?" (goal-probe.json, goal-probe.png, reach-frames.png; reach-episodes/ and
# reach-first-frames/ the same; goal-count/ and goal-count-160/) needs no trained policy; chapters "Does the policy
# read the goal?" and "What would make it read the goal?" (goal-reach/, data-validation/) look at where the demo's
# trained policy (DEMO, from `make demo`) ends its reach episodes and set options trained otherwise against it.
# The steps' times go to steps.json.
#   RUN=/tmp/eva-case-study EPISODES=30 REACH_EPISODES=80 STRIDE=10 bash docs/case-study.sh
#   STEPS="goal-count starts" bash docs/case-study.sh     # only the named steps (each under 10 minutes)
#   STEPS="$(grep -o '^DATA_STEPS="[^"]*' docs/case-study.sh | cut -d'"' -f2)" bash docs/case-study.sh  # chapter 2
# Budget: about 36 minutes from nothing, every step under 10 (measured step by step on a shared 2-core AMD EPYC
# under load, so an upper bound: the "times" block of docs/case-study.md); run it in parts with STEPS to keep a
# run under 20 minutes. Resumable: collect skips what RUN already holds. One process at a time, one thread
# (OMP_NUM_THREADS=1).
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${RUN:-/tmp/eva-case-study}
EPISODES=${EPISODES:-30}
REACH_EPISODES=${REACH_EPISODES:-80}
STRIDE=${STRIDE:-10}
ALL_STEPS="collect probe collect-reach probe-reach first-frames goal-count goal-count-160 starts"
DATA_STEPS="demo-validation all-x4 raw-features data-validation goal-reach goal-reach-button"
STEPS=${STEPS:-$ALL_STEPS}
DEMO=${DEMO:-runs/demo}                # the trained demo run (make demo) the data chapter compares against
DATA=${DATA:-runs/case-study-data}     # the data chapter's runs: $DATA-all-x4
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} MUJOCO_GL=${MUJOCO_GL:-egl}
TIMES=$(mktemp)
trap 'rm -f "$TIMES"' EXIT

# step NAME STORED COMMAND...: runs COMMAND when STEPS names NAME; then records its name, start, end, the 1-minute
# load average before and after, and whether STORED (a file) was already there (stored) or not (fresh) into
# docs/case-study/steps.json and the document's "times" block (a later step's failure keeps this one's time).
step() {
  local name=$1 stored=$2 began=fresh start load
  shift 2
  [[ " $STEPS " == *" $name "* ]] || return 0
  [[ -e $stored ]] && began=stored
  start=$(date +%s.%N) load=$(cut -d' ' -f1 /proc/loadavg)
  "$@"
  printf '%s\t%s\t%s\t%s\t%s\t%s\n' "$name" "$start" "$(date +%s.%N)" "$load" "$(cut -d' ' -f1 /proc/loadavg)" \
    "$began" >"$TIMES"
  # shellcheck disable=SC2086 # the step names, one word each
  .venv/bin/python -m probes.case_study_times --steps "$TIMES" --record docs/case-study/steps.json \
    --document docs/case-study.md --order $ALL_STEPS $DATA_STEPS
}
probe() { .venv/bin/python -m probes.goal_probe --folds 5 --components 128 --seed 0 --n-boot 2000 "$@"; }

# Demonstrations of the two tasks Stage 2 fails most, at the demo's 128 px, from the demo's training seeds.
step collect "$RUN/demos.h5" .venv/bin/eva-lab collect --run "$RUN" --suite mt-easy \
  --tasks reach-v3 button-press-topdown-v3 --episodes-per-task "$EPISODES" --seed 0
# The stored states re-rendered: as collected (128), goal hidden (128x0), goal radius x3 (128x3), and at 224 px.
step probe "" probe --run "$RUN" --out docs/case-study --conditions 128 128x0 128x3 224 --stride "$STRIDE" \
  --document docs/case-study.md
# Reach alone with more episodes (a goal is constant within an episode: each fit sees as many goals as episodes).
step collect-reach "$RUN-reach/demos.h5" .venv/bin/eva-lab collect --run "$RUN-reach" --suite mt-easy \
  --tasks reach-v3 --episodes-per-task "$REACH_EPISODES" --seed 0
step probe-reach "" probe --run "$RUN-reach" --out docs/case-study/reach-episodes --conditions 128 128x0 128x3 \
  --stride "$STRIDE" --document docs/case-study.md --block episodes
# The first frame of every reach episode alone (STRIDE past any episode's length): the hand has not moved yet,
# so only the drawn goal can tell where it is.
step first-frames "" probe --run "$RUN-reach" --out docs/case-study/reach-first-frames \
  --conditions 128 128x0 128x3 --stride 1000 --document docs/case-study.md --block first-frames
# The same number of episodes with 10, 20, 40 or 80 distinct goals (the expert's actions noisy, so an episode
# that repeats a goal is a new trajectory), probed on held-out episodes and on held-out goals.
step goal-count "" .venv/bin/python -m probes.goal_count episodes --out docs/case-study/goal-count \
  --episodes 80 --distinct 10 20 40 80 --conditions 128 128x0 --stride "$STRIDE" --document docs/case-study.md
# The same at twice the episodes, 20 to 160 distinct goals: does the read-out on held-out goals still rise past 80?
step goal-count-160 "" .venv/bin/python -m probes.goal_count episodes --out docs/case-study/goal-count-160 \
  --episodes 160 --distinct 20 40 80 160 --conditions 128 128x0 --stride "$STRIDE" --document docs/case-study.md \
  --block goal-count-160
# First frames of many seeded starts (no rollout needed): the goal where the hand has not moved, 50 to 400 goals.
step starts "" .venv/bin/python -m probes.goal_count starts --out docs/case-study/goal-count \
  --goals 50 100 200 400 --conditions 128 128x0 128x3 --document docs/case-study.md

# -- chapters 2 and 3: does the policy read the goal, and what would make it? (needs DEMO, a finished `make demo`) --
# Everything as the demo does it (eva_lab/demo.py FULL: 25 demonstrations per task from seed 0, Stages 1 and 2 of
# 1000 and 1500 steps, the Stage 2 proposal evaluated with K = 8 and T = 200 by two workers), two threads for
# training, the demonstrations alone changed.
eva() { OMP_NUM_THREADS=2 .venv/bin/eva-lab "$@"; }
evaluate() {  # RUN CHECKPOINT SPLIT
  eva eval --run "$1" --checkpoint "$2" --mode proposal --split "$3" --episodes-per-task 20 --execute 8 \
    --workers 2 --max-steps 200
}
data_run() {  # NAME COLLECT-FLAGS...: collected, encoded, Stages 1-2 trained, Stage 2 on the validation starts
  local run=$DATA-$1
  shift
  eva collect --run "$run" --suite mt-easy --workers 2 --seed 0 "$@"
  eva encode --run "$run"
  eva train --run "$run" --stage 1 --preset small --train-steps 1000
  eva train --run "$run" --stage 2 --preset small --train-steps 1500
  evaluate "$run" stage2 validation
}
train_and_evaluate() {  # RUN VARIANT: a Stage 2 variant of RUN trained as the demo trains Stage 2, on validation
  eva train --run "$1" --stage 2 --preset small --train-steps 1500 --variant "$2"
  evaluate "$1" "stage2-$2" validation
}
compare() { .venv/bin/python -m probes.run_compare --baseline "$DEMO" --document docs/case-study.md "$@"; }

step demo-validation "$DEMO/eval/stage2_proposal_s5_k8_t200_validation.json" evaluate "$DEMO" stage2 validation
# Every task with four times the demonstrations (100 reach goals instead of 25).
step all-x4 "$DATA-all-x4/demos.h5" data_run all-x4 --episodes-per-task 100
# The policy reading the frozen encoder's features instead of the world model's c_t (the paper's ablation).
step raw-features "$DEMO/eval/stage2-raw-features_proposal_s5_k8_t200_validation.json" train_and_evaluate "$DEMO" raw-features
step data-validation "" compare --run "all x4=$DATA-all-x4" --run "raw features=$DEMO@stage2-raw-features" \
  --split validation --out docs/case-study/data-validation --block data-validation
# Where the demo's Stage 2 (and each option's) ends its reach episodes against where the goal is.
step goal-reach "" .venv/bin/python -m probes.goal_reach --run "$DEMO" --checkpoint stage2 \
  --checkpoint stage2-raw-features --checkpoint "$DATA-all-x4@stage2" --starts 40 --out docs/case-study/goal-reach \
  --document docs/case-study.md
# The same for button-press-topdown: does the hand end over the button (its position the target)?
step goal-reach-button "" .venv/bin/python -m probes.goal_reach --run "$DEMO" --task button-press-topdown-v3 \
  --checkpoint stage2 --starts 40 --out docs/case-study/goal-reach-button --document docs/case-study.md \
  --block goal-reach-button
