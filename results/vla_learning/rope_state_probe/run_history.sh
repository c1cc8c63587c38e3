#!/bin/bash
# Issue 13: does a short history of the robot state (or the previous action) let the privileged-state
# probe keep track of Rope Pulling's pull cycle? 160 state-only oracle demonstrations (seeds 0-159,
# the failures left out), the probe's MLP, 10 actions run per chunk (as the VLAs run them), 30
# validation nominal starts per variant. Outputs: $O/<variant>/summary.json, trials.jsonl.
set -e
cd "$(git rev-parse --show-toplevel 2>/dev/null || echo /work/main)"
O=${O:-/work/exp/rope_probe}
P="python results/vla_learning/rope_state_probe/probe.py --collect 160 --trials 30 --execute 10"
run() { local name=$1; shift; [ -e $O/$name/summary.json ] || .venv/bin/$P --out $O/$name "$@" > $O/$name.log 2>&1; }
run exec10
run hist2_s10 --history 2 --stride 10
run prevact --prev-action
run hist2_s10_prevact --history 2 --stride 10 --prev-action
# twice the demonstrations (seeds 0-319; the 160-demonstration cache is extended), no history
[ -e $O/d320_exec10/summary.json ] || .venv/bin/python results/vla_learning/rope_state_probe/probe.py --collect 320 \
    --trials 30 --execute 10 --out $O/d320_exec10 > $O/d320_exec10.log 2>&1
