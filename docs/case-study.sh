#!/usr/bin/env bash
# Regenerates every number and figure of docs/case-study.md, chapter "Is it perception?", into docs/case-study/
# (goal-probe.json, goal-probe.png, reach-frames.png; reach-episodes/ and reach-first-frames/ the same) and the
# chapter's three generated blocks. No trained policy needed.
#   RUN=/tmp/eva-case-study EPISODES=30 REACH_EPISODES=80 STRIDE=10 bash docs/case-study.sh
# Resumable: collect skips what RUN already holds. One process at a time, one thread (OMP_NUM_THREADS=1).
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${RUN:-/tmp/eva-case-study}
EPISODES=${EPISODES:-30}
REACH_EPISODES=${REACH_EPISODES:-80}
STRIDE=${STRIDE:-10}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} MUJOCO_GL=${MUJOCO_GL:-egl}
started=$(date +%s)
# Demonstrations of the two tasks Stage 2 fails most, at the demo's 128 px, from the demo's training seeds.
.venv/bin/eva-lab collect --run "$RUN" --suite mt-easy --tasks reach-v3 button-press-topdown-v3 \
  --episodes-per-task "$EPISODES" --seed 0
# The stored states re-rendered: as collected (128), goal hidden (128x0), goal radius x3 (128x3), and at 224 px.
.venv/bin/python -m probes.goal_probe --run "$RUN" --out docs/case-study --conditions 128 128x0 128x3 224 \
  --stride "$STRIDE" --folds 5 --components 128 --seed 0 --n-boot 2000 \
  --document docs/case-study.md --started "$started"
# Reach alone with more episodes (a goal is constant within an episode: each fit sees as many goals as episodes).
.venv/bin/eva-lab collect --run "$RUN-reach" --suite mt-easy --tasks reach-v3 --episodes-per-task "$REACH_EPISODES" --seed 0
.venv/bin/python -m probes.goal_probe --run "$RUN-reach" --out docs/case-study/reach-episodes \
  --conditions 128 128x0 128x3 --stride "$STRIDE" --folds 5 --components 128 --seed 0 --n-boot 2000 \
  --document docs/case-study.md --block episodes --started "$started"
# The first frame of every reach episode alone (STRIDE past any episode's length): the hand has not moved yet,
# so only the drawn goal can tell where it is.
.venv/bin/python -m probes.goal_probe --run "$RUN-reach" --out docs/case-study/reach-first-frames \
  --conditions 128 128x0 128x3 --stride 1000 --folds 5 --components 128 --seed 0 --n-boot 2000 \
  --document docs/case-study.md --block first-frames --started "$started"
