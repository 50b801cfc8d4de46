#!/usr/bin/env bash
# Real time, A B A B: the three services (deploy/up, the shipped model, healthy, no retraining)
# for 300 s each, the planner's plan_wait_ms at 14 (B, the default) or 0 (A, before it existed).
# Writes summary.txt (falls from the sim's log; the monitor's last line: x after 300 s) and the
# monitor's views. Needs the machine to itself (2 cores): ~22 minutes.
#   results/walking-bus/plan-wait/run.sh [OUT_DIR]
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../../.."
out=${1:-results/walking-bus/plan-wait}
tmp=$(mktemp -d)
for arm in A B; do
  wait_ms=0.0; [[ $arm == B ]] && wait_ms=14.0
  sed -e "s/^min_transitions = 500/min_transitions = 100000000/" \
      -e "s/^plan_wait_ms = 14.0 /plan_wait_ms = $wait_ms /" configs/services.toml > "$tmp/$arm.toml"
  grep -q "^plan_wait_ms = $wait_ms" "$tmp/$arm.toml"
done
: > "$out/summary.txt"
for round in 1 2; do for arm in B A; do
  rm -rf runs/model-server
  deploy/up --config "$tmp/$arm.toml" > /dev/null
  target/release/hobble monitor --credentials deploy/credentials --for-s 300 --plain \
    --refresh-ms 5000 > "$out/monitor-$arm$round.txt" 2>&1
  cp runs/deploy/logs/sim.log "$tmp/sim-$arm$round.log"
  deploy/down > /dev/null 2>&1
  falls=$(sed 's/\x1b\[[0-9;]*m//g' "$tmp/sim-$arm$round.log" | grep -c "fallen=true" || true)
  echo "$arm$round falls=$falls last: $(grep '^r0' "$out/monitor-$arm$round.txt" | tail -1)" >> "$out/summary.txt"
done; done
