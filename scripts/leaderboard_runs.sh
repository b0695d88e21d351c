#!/usr/bin/env bash
# The leaderboard's runs, in order of priority, one torch thread each; start it in as many shells as there are
# cores and the lanes share the list. A run whose record exists is skipped; a run killed part way resumes from
# its checkpoint.  Usage: bash scripts/leaderboard_runs.sh
set -uo pipefail
cd "$(dirname "$0")/.."
runs=()
for task in hopper-mixed hopper-medium hopper-random; do for seed in 0 1 2; do runs+=("bc $task $seed"); done; done
for task in hopper-mixed hopper-medium hopper-random; do for seed in 0 1 2; do runs+=("combo $task $seed"); done; done
# Then the learned-cost agents: ORIL and TGR task by task, then CAMERON. Within a task, neighbouring runs (which
# two lanes run at once) use different seeds, so that two lanes do not train the same (task, seed) dynamics
# ensemble at the same time.
for task in hopper-mixed hopper-medium hopper-random; do
  for run in "oril 0" "oril 1" "tgr 0" "oril 2" "tgr 1" "tgr 2"; do
    read -r agent seed <<< "$run"; runs+=("$agent $task $seed")
  done
done
for task in hopper-mixed hopper-medium hopper-random; do for seed in 0 1 2; do runs+=("cameron $task $seed"); done; done
for seed in 0 1 2; do runs+=("cameron hopper-mixed $seed f_D=0"); done
# A lane claims a run by writing its PID beside the record; a claim whose process is gone is taken over.
claim_run() {
  local claim=$1 owner
  owner=$(cat "$claim" 2>/dev/null) && kill -0 "$owner" 2>/dev/null && [ "$owner" != $$ ] && return 1
  mkdir -p "$(dirname "$claim")" && echo $$ > "$claim"
}
for run in "${runs[@]}"; do
  read -r agent task seed override <<< "$run"
  label=$agent; extra=()
  if [ -n "${override:-}" ]; then label="$agent+$override"; extra=(--set "$override"); fi
  record="leaderboard/results/$task/$label/seed-$seed.json"
  [ -f "$record" ] && continue
  claim="${record%.json}.lane"
  claim_run "$claim" || continue
  resume=(); [ -f "${record%.json}/checkpoint.pt" ] && resume=(--resume)
  echo "== $(date -u +%H:%M:%S) $agent $task seed $seed ${override:-}"
  .venv/bin/offirl-bench eval --agent "$agent" --task "$task" --seed "$seed" --threads 1 --out leaderboard/results \
    "${extra[@]}" "${resume[@]}"
  rm -f "$claim"
done
