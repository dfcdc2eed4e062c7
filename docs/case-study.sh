#!/usr/bin/env bash
# Regenerates every number and figure of docs/case-study.md, chapter "Is it perception?", into docs/case-study/
# (goal-probe.json, goal-probe.png, reach-frames.png; reach-episodes/ and reach-first-frames/ the same; goal-count/
# and goal-count-160/; the steps' times in steps.json) and the chapter's generated blocks. No trained policy needed.
#   RUN=/tmp/eva-case-study EPISODES=30 REACH_EPISODES=80 STRIDE=10 bash docs/case-study.sh
#   STEPS="goal-count starts" bash docs/case-study.sh     # only the named steps (each under 10 minutes)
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
STEPS=${STEPS:-$ALL_STEPS}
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
    --document docs/case-study.md --order $ALL_STEPS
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
