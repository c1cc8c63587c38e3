#!/bin/bash
# Issue 13: the state-feedback Rope expert (reactive.py) as demonstrator and as DAgger's labeller.
# 1. the expert alone on 30 validation nominal starts; 2. BC on 80 / 160 of its state-only demonstrations
# (collect-block seeds 0-159, 20,000 / 10,000 steps, 10 actions per chunk); 3. DAgger from the 80-demo probe:
# labels of the next visited states (v4_reactive), the expert's own chunks from a saved sim state every 5th
# visited state (v5_reactive_chunk, fit seeds 0 and 1), and the demonstrations-only control.
# The image twin (pi_base on 40 of its image demonstrations) is ../rope_reactive40/run.sh.
# Outputs under $O; the committed small files are reactive/ (4-5: reactive/xy*_d160, dart0.05_d160) and
# dagger/v4_reactive, v5_*, control_reactive, oracle_bce/ (6).
set -e
cd "$(git rev-parse --show-toplevel 2>/dev/null || echo /work/main)"
O=${O:-/work/exp/probe}
P=results/vla_learning/rope_state_probe
.venv/bin/python $P/reactive.py --episodes 30 --out $O/expert_val30.jsonl
.venv/bin/python $P/probe.py --collect 80 --expert reactive --execute 10 --steps 10000 --out $O/reactive_d80
.venv/bin/python $P/probe.py --collect 160 --expert reactive --execute 10 --steps 20000 --out $O/reactive_d160
D=".venv/bin/python $P/dagger.py --expert reactive --demos 80 --init $O/reactive_d80/probe.pt --steps 5000"
$D --iterations 2 --rollouts 40 --out $O/dagger_reactive
$D --iterations 3 --rollouts 40 --chunk-every 5 --out $O/dagger_reactive_chunk
$D --iterations 2 --rollouts 40 --chunk-every 5 --seed 1 --out $O/dagger_reactive_chunk_s1
$D --iterations 3 --demos-only --out $O/dagger_reactive_control
# 4. a learner-aware expert: looser tolerances (descend / close within XY of the link, close within BAND above it)
#    alone on the 30 validation starts, then BC on 160 of its demonstrations (as reactive_d160)
for t in "0.015 0.01" "0.02 0.012" "0.03 0.02"; do
  set -- $t
  .venv/bin/python $P/reactive.py --episodes 30 --xy-tol $1 --grasp-band $2 --out $O/expert_val30_xy$1_b$2.jsonl
done
for t in "0.015 0.01" "0.02 0.012"; do
  set -- $t
  .venv/bin/python $P/probe.py --collect 160 --expert reactive --expert-xy-tol $1 --expert-grasp-band $2 \
    --execute 10 --steps 20000 --out $O/reactive_xy$1_d160
done
# 5. DART: the default expert demonstrates with Gaussian noise (std 0.05 action units = 5 mm) on its executed
#    position deltas, its clean actions recorded; 6. the gripper classified (--gripper-bce) on 160 oracle demos
#    (the twin of history/exec10)
.venv/bin/python $P/probe.py --collect 160 --expert reactive --dart 0.05 --execute 10 --steps 20000 --out $O/reactive_dart0.05_d160
.venv/bin/python $P/probe.py --collect 160 --gripper-bce --execute 10 --steps 20000 --out $O/oracle_bce_d160
