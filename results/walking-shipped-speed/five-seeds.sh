#!/bin/bash
# Seeds 1-4 of every case for noise_scale 0.5 + the 0.8 m/s target; skips episodes already run.
cd "$(dirname "$0")/../.."   # the repository root
cases="none 0 1 2 3 4 5 6 7 0:locked 1:locked 2:locked 3:locked 4:locked 5:locked 6:locked 7:locked 3,6 0,5"
for s in 1 2 3 4; do for c in $cases; do
  n=$(echo $c | tr ":," "-_")
  [ -f runs/noise/out/cap0.8/c$n-s$s/summary.json ] || [ -d runs/noise/out/cap0.8/c$n-s$s ] || echo "$s $c"
done; done | xargs -P 2 -L 1 bash -c 'n=$(echo $1 | tr ":," "-_"); RAYON_NUM_THREADS=1 runs/noise/hobble-ns evaluate --config configs/evaluate-walking.toml --damage "$1" --seeds $0, --planner noise_scale=0.5 --reward results/walking-noise-scale/reward-speed0.8.toml --out runs/noise/out/cap0.8/c$n-s$0 > runs/noise/out/log-cap0.8-$n-s$0.txt 2>&1'
echo done
