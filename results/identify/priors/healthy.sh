#!/bin/bash
# results/identify/priors: false alarms on a healthy robot at the estimator's defaults of 55badb0
# (extra_motor_prior_nats 7, weak_prior_nats 10), 30 x 120 s per block, the mirror model.
#   results/identify/priors/healthy.sh d 30      # seeds 30-59 into healthy-d
#   results/identify/priors/healthy.sh f 47 13   # seeds 47-59 into healthy-f (the rest of a stopped block)
cd "$(dirname "$0")/../../.."
B=target/release/hobble
O=results/identify/priors
block=$1 first=$2 count=${3:-30}
seeds=$(seq -s, "$first" $((first + count - 1)))
t0=$(date +%s)
$B evaluate --checkpoint assets/models/quadruped-pe-mirror.safetensors --no-gait --damage-source estimated \
  --damage none --seeds "$seeds" --seconds 120 --out $O/healthy-$block > $O/healthy-$block.log 2>&1
echo "healthy-$block rc=$? wall=$(( $(date +%s)-t0 )) s $(date -u +%H:%M) commit $(git rev-parse --short HEAD)" >> $O/runs.log
