#!/usr/bin/env bash
# The thread-policy measurement of issue 15: `offirl-bench bench` on the main command's two cases (the COMBO
# learner at the paper's sizes and the 7 x 4x200 dynamics ensemble), quiet and beside one competing CPU-bound
# process, for --threads auto, 1 and 2. Other offirl-bench processes are paused (SIGSTOP) while it measures.
# Usage: bash scripts/threads_bench.sh OUT_DIR
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: threads_bench.sh OUT_DIR}; mkdir -p "$out"
paused=$(pgrep -f "offirl_bench.cli eval" || true)
[ -n "$paused" ] && kill -STOP $paused
trap '[ -n "$paused" ] && kill -CONT $paused; [ -n "${hog:-}" ] && kill $hog' EXIT
bench() { .venv/bin/offirl-bench bench --repeats 7 --threads "$2" --only "paper sizes" "7 x 4x200, batch" --out "$out/$1-$2.json"; }
sleep 2
for t in auto 1 2; do echo "== quiet, --threads $t"; bench quiet $t; done
python3 -c "while True: pass" & hog=$!
sleep 1
for t in auto 1 2; do echo "== beside one CPU-bound process, --threads $t"; bench loaded $t; done
