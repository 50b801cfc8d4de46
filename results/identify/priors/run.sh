#!/bin/bash
# results/identify/priors: the estimator's log prior per damaged motor (binaries: prior12 of b76535b, the others of the commit that adds `extra_motor_prior_nats`).
cd /work/main
B=target/release/hobble
O=results/identify/priors
for v in "$@"; do
  [ -f $O/$v.toml ] || continue   # a setting dropped before it ran
  t0=$(date +%s)
  $B evaluate --config $O/$v.toml --out $O/$v > $O/$v.log 2>&1
  echo "$v rc=$? wall=$(( $(date +%s)-t0 )) s $(date -u +%H:%M)" >> $O/runs.log
done
