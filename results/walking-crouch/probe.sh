#!/usr/bin/env bash
# The torso-height probes of results/walking-crouch: seeds 0 and 1, 30 s, no trot. The dead knees
# under four height targets (the default 0.34 m and 0.30 / 0.28 / 0.26 m, all at weight 300), then
# the locked knees and the unseen pairs under 0.34 and 0.28 m. About 20 minutes on 2 cores.
#
#   results/walking-crouch/probe.sh [OUT]        # OUT defaults to runs/walking-crouch-probe
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
out=${1:-runs/walking-crouch-probe}
mkdir -p "$out"
hobble=${HOBBLE:-target/release/hobble}
reward() {  # the crouch reward file with its height target replaced by $1
  sed "s/^height_target = .*/height_target = $1/" configs/reward-crouch-0.28.toml >"$out/reward-$1.toml"
  echo "$out/reward-$1.toml"
}
for h in 0.34 0.28 0.30 0.26; do
  "$hobble" evaluate --config configs/evaluate-walking.toml --reward "$(reward $h)" \
    --damage "1;3;5;7" --seeds 2 --seconds 30 --no-gait --out "$out/dead-knees-h$h"
done
for h in 0.34 0.28; do
  "$hobble" evaluate --config configs/evaluate-walking.toml --reward "$(reward $h)" \
    --damage "1:locked;3:locked;5:locked;7:locked;0,5;3,6" --seeds 2 --seconds 30 --no-gait \
    --out "$out/locked-knees-pairs-h$h"
done
