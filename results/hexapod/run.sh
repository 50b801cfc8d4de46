#!/usr/bin/env bash
# The hexapod beside the quadruped (issue 18): the quick profile's proposed method, seed 0, on each
# robot, then `hobble evaluate` of each final model (mpc, the gait beside it) on healthy + the
# robot's unseen singles and pairs, 3 seeds x 10 s. Run from the repository root:
#   HOBBLE=target/release/hobble results/hexapod/run.sh
set -euo pipefail
hobble=${HOBBLE:-target/release/hobble}
out=results/hexapod
"$hobble" train --config configs/hexapod-quick.toml --out "$out/train-hexapod"
"$hobble" train --config configs/quick.toml --method proposed --seed 0 --out "$out/train-quadruped"
"$hobble" evaluate --run "$out/train-hexapod" --preset realtime-cpu --asset assets/hexapod.xml \
  --damage none --damage-sets configs/hexapod-damage_sets.toml --splits test_single,test_pair \
  --seeds 3 --seconds 10 --out "$out/evaluate-hexapod"
"$hobble" evaluate --run "$out/train-quadruped" --preset realtime-cpu \
  --damage none --damage-sets configs/damage_sets.toml --splits test_single,test_pair \
  --seeds 3 --seconds 10 --out "$out/evaluate-quadruped"
