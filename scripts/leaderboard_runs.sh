#!/usr/bin/env bash
# The leaderboard's runs, in order of priority, in LANES parallel lanes (default 1) of one torch thread each.
# A run whose record exists is skipped; a run killed part way resumes from its checkpoint.
# Usage: bash scripts/leaderboard_runs.sh [LANE] [LANES]   e.g. run lanes 0 and 1 of 2 in two shells.
set -uo pipefail
cd "$(dirname "$0")/.."
lane=${1:-0}; lanes=${2:-1}
runs=()
for task in hopper-mixed hopper-medium hopper-random; do for seed in 0 1 2; do runs+=("bc $task $seed"); done; done
for seed in 0 1 2; do
  runs+=("cameron hopper-mixed $seed" "combo hopper-medium $seed" "oril hopper-mixed $seed" "tgr hopper-mixed $seed"
         "combo hopper-mixed $seed" "cameron hopper-medium $seed" "cameron hopper-random $seed"
         "oril hopper-medium $seed" "oril hopper-random $seed" "tgr hopper-medium $seed" "tgr hopper-random $seed"
         "cameron hopper-mixed $seed f_D=0")
done
i=0
for run in "${runs[@]}"; do
  i=$((i + 1))
  [ $(( (i - 1) % lanes )) -eq "$lane" ] || continue
  read -r agent task seed override <<< "$run"
  label=$agent; extra=()
  if [ -n "${override:-}" ]; then label="$agent+$override"; extra=(--set "$override"); fi
  record="leaderboard/results/$task/$label/seed-$seed.json"
  [ -f "$record" ] && continue
  resume=(); [ -f "${record%.json}/checkpoint.pt" ] && resume=(--resume)
  echo "== $(date -u +%H:%M:%S) $agent $task seed $seed ${override:-}"
  .venv/bin/offirl-bench eval --agent "$agent" --task "$task" --seed "$seed" --threads 1 --out leaderboard/results \
    "${extra[@]}" "${resume[@]}"
done
