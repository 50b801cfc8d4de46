#!/bin/bash
# The final estimator's runs of results/identify/change-point (binary of 49b69df), in the order they ran.
# Earlier folders: dead-mirror-unclipped (binary of a2bcf4a) and dead-mirror-clip4 (see README.md) ran the first line's command.
cd /work/main
B=target/release/hobble
M=assets/models/quadruped-pe-mirror.safetensors
O=results/identify/change-point
run() { local name=$1; local src=$2; shift 2; local t0=$(date +%s); $B evaluate --checkpoint $M --no-gait --damage-source $src "$@" --out $O/$name > $O/$name.log 2>&1; echo "$name rc=$? wall=$(( $(date +%s)-t0 )) s $(date -u +%H:%M)" >> $O/runs.log; }
run dead-mirror estimated --damage "0;1;2;3;4;5;6;7;0,5;3,6" --seeds 5 --seconds 12 --fault-after 3,8
run dead-mirror-true true --damage "0;1;2;3;4;5;6;7;0,5;3,6" --seeds 5 --seconds 12 --fault-after 3,8
run locked-weak-mirror estimated --damage "0:locked;1:locked;2:locked;3:locked;4:locked;5:locked;6:locked;7:locked;0:weak=0.3;1:weak=0.3;2:weak=0.3;3:weak=0.3;4:weak=0.3;5:weak=0.3;6:weak=0.3;7:weak=0.3" --seeds 3 --seconds 12 --fault-after 3,8
run healthy-mirror-a estimated --damage none --seeds 0,1,2,3,4,5,6,7,8,9 --seconds 120
run healthy-mirror-b estimated --damage none --seeds 10,11,12,13,14,15,16,17,18,19 --seconds 120
