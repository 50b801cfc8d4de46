#!/usr/bin/env bash
# The heading-cost probe of results/walking-heading: the cases that turn (0 and 2 dead, 3 locked),
# seeds 0 and 1, 30 s, no trot, under heading_cost 10 (the default when it ran), 30 and 100 (the
# default since). About 7 minutes on 2 cores.
#
#   results/walking-heading/probe.sh [OUT]       # OUT defaults to runs/walking-heading-probe
#   python3 results/walking-crouch/probe_table.py OUT/heading-{10,30,100} > results/walking-heading/probe.md
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
out=${1:-runs/walking-heading-probe}
mkdir -p "$out"
hobble=${HOBBLE:-target/release/hobble}
for cost in 10 30 100; do
  sed "s/^heading_cost = .*/heading_cost = $cost/" configs/reward-heading-100.toml >"$out/reward-$cost.toml"
  "$hobble" evaluate --config configs/evaluate-walking.toml --reward "$out/reward-$cost.toml" \
    --damage "0;2;3:locked" --seeds 2 --seconds 30 --no-gait --out "$out/heading-$cost"
done
