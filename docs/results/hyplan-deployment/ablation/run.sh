#!/bin/bash
# The ablation table of issue 11: every HyPlan variant on the same stratified test scenes
# (30 per scenario, scene seed 0), one torch thread per process, two processes (the machine
# has two cores). Load-independent: a cap of 3 trials per decision (what the 0.1 s budget
# buys HyPlan on the idle machine: PTN 2.9 full, 3.4 no-pruning) with a 1 s budget that
# does not bind, so the episodes do not depend on what else the machine runs.
#   docs/results/hyplan-deployment/ablation/run.sh A   (full, no-calibration, training-planner)
#   docs/results/hyplan-deployment/ablation/run.sh B   (no-pruning, no-prediction)
# then: hyplan metrics runs/ablation/* --same-scenes --out docs/results/hyplan-deployment/ablation
set -e
cd "$(dirname "$0")/../../../.."
LIMIT=${LIMIT:-30}
case "$1" in
  A) VARIANTS="full no-calibration training-planner" ;;
  B) VARIANTS="no-pruning no-prediction" ;;
  *) VARIANTS="$*" ;;
esac
for v in $VARIANTS; do
  .venv/bin/hyplan evaluate --agent hyplan --variant "$v" --split test --limit "$LIMIT" \
    --set search.max_trials=${TRIALS:-3} --set search.time_budget_s=1.0 \
    --threads 1 --out "runs/ablation/$v" --json "runs/ablation/$v.json"
done
