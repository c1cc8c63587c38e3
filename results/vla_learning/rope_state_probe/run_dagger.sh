#!/bin/bash
# Issue 13: DAgger on the privileged-state Rope probe. Every variant starts from history/exec10's probe
# (160 state-only demonstrations, 20,000 steps, 10 actions per chunk; 9/30 validation starts) and runs 40
# labelled rollouts of the current policy per iteration (collect-block seeds from 5,000), then a
# warm-started 5,000-step fit on demonstrations + rollouts; 30 validation nominal starts per iteration.
# The controls fit the demonstrations alone the same way. Outputs: $O/<variant>/iterations.jsonl, it<k>/.
# (v1_lr1e-3 ran dagger.py of commit 101c815: the shadow oracle re-planned only a grasp whose link was
# > 4 cm from the TCP while lifting or pulling, and the fits peaked at lr 1e-3.)
set -e
cd "$(git rev-parse --show-toplevel 2>/dev/null || echo /work/main)"
O=${O:-/work/exp/rope_probe}
INIT=${INIT:-$O/exec10/probe.pt}   # from run_history.sh
D="python results/vla_learning/rope_state_probe/dagger.py --init $INIT --steps 5000"
run() { local name=$1; shift; .venv/bin/$D --out $O/$name "$@" > $O/$name.log 2>&1; }
run dagger_control_lr1e-3 --demos-only --iterations 2 --lr 1e-3
run dagger_control_v2 --demos-only --iterations 2
run dagger_v2 --iterations 1 --rollouts 40
run dagger_v3 --iterations 2 --rollouts 40 --shadow-tol 0.015 0.02
