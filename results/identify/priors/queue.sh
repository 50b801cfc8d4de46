#!/bin/bash
# Waits for the running extra7-weak10 evaluation (started by run.sh), logs it, then runs the rest.
cd /work/main
O=results/identify/priors
t0=$(date -d "$(ps -o lstart= -p $1)" +%s)
while kill -0 $1 2>/dev/null; do sleep 10; done
echo "extra7-weak10 rc=? wall=$(( $(date +%s)-t0 )) s $(date -u +%H:%M)" >> $O/runs.log
$O/run.sh locked-weak-extra7-weak10 extra7   # extra7 (weak 5) was dropped before it ran: run.sh skips a missing spec
