#!/usr/bin/env bash
# The dead knee on the bus: the three services (deploy/up, no auth, a fresh model-server folder,
# so the shipped model), real time, fr_knee killed 10 s into a 70 s recording of the states; once
# with the default reward (the dead knee's keys in force after the fault) and once with the
# `dead_knee` lines taken out of the config (the reward before). About 3 minutes; nothing else
# should run on the 2 cores.
#
#   results/walking-dead-knee/bus.sh [OUT]    # OUT defaults to runs/walking-dead-knee-bus
#   MOTOR=fl_hip KEY=dead_hip results/walking-dead-knee/bus.sh OUT   # another fault and key
#                                                                     (results/walking-dead-hip)
#   PYTHONPATH=target/tmp/python-mcap python3 results/walking-dead-knee/bus_walk.py OUT/{with,without}.mcap
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
out=${1:-runs/walking-dead-knee-bus}
motor=${MOTOR:-fr_knee}
key=${KEY:-dead_knee}
mkdir -p "$out"
hobble=${HOBBLE:-target/release/hobble}
for variant in with without; do
  config=$out/services-$variant.toml
  sed "s#^data_dir = .*#data_dir = \"$out/model-server-$variant\"#" configs/services.toml >"$config"
  [[ $variant == without ]] && sed -i "/^$key = /d" "$config"
  rm -rf "$out/model-server-$variant"
  deploy/up --no-auth --config "$config"
  sleep 2
  "$hobble" record --for-s 70 --keys 'hobble/r0/state' --out "$out/$variant.mcap" >"$out/record-$variant.log" 2>&1 &
  recorder=$!
  sleep 10
  "$hobble" fault --robot r0 --motor "$motor" --mode dead >"$out/fault-$variant.log" 2>&1
  wait "$recorder"
  cp runs/deploy/logs/planner.log "$out/planner-$variant.log"
  deploy/down
done
