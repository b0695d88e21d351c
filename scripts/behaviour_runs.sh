#!/usr/bin/env bash
# The behaviour policies and datasets still to make, one torch thread: for each environment without a recipe,
# train (or resume) SAC until its evaluated return reaches the issue's target, pick the policies, build the data.
# Killed part way, it resumes from the last 10k-step checkpoint.  Usage: bash scripts/behaviour_runs.sh [ENV...]
set -euo pipefail
cd "$(dirname "$0")/.."
declare -A target=([hopper]=3000 [halfcheetah]=7000 [ant]=3000)
max_steps=2000000  # the replay buffer holds every step; SAC's usual 1M is reached first on Hopper and HalfCheetah
envs=("$@"); [ ${#envs[@]} -gt 0 ] || envs=(halfcheetah ant)
for env in "${envs[@]}"; do
  if [ ! -f "offirl_bench/datasets/recipes/$env.json" ]; then
    echo "== $(date -u +%H:%M:%S) SAC $env until return ${target[$env]}"
    .venv/bin/offirl-bench datasets train-policy --env "$env" --resume --threads 1 --stop-at-return "${target[$env]}" \
      --total-steps "$max_steps"
    last=$(.venv/bin/python -c "from offirl_bench.behaviour import read_curve; from offirl_bench.results import POLICY_WORKDIR; \
print(round(read_curve(POLICY_WORKDIR / '$env' / 'curve.csv')[-1]['eval_return']))")
    if [ "$last" -lt "${target[$env]}" ]; then
      echo "== $env stopped at $max_steps steps with return $last, below ${target[$env]}: raise max_steps and rerun"
      exit 1
    fi
    .venv/bin/offirl-bench datasets pick-policies --env "$env"
    .venv/bin/offirl-bench idle-mmd --task "$env-mixed" --pick-from "$HOME/.cache/offirl-bench/policies/$env"
  fi
  echo "== $(date -u +%H:%M:%S) datasets of $env"
  .venv/bin/offirl-bench datasets build --env "$env"
done
