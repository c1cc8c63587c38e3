#!/bin/bash
# Issue 13, part 7: how many demonstrations does behaviour cloning of the Rope oracle need with the rope's
# exact state? The probe with the classified gripper (--gripper-bce, the best probe of part 6) on 40, 160,
# 320 and 640 state-only oracle demonstrations (collect-block seeds 0..N-1), three fit seeds each, 20,000
# steps, 10 actions per chunk, the 30 validation nominal starts. 160 is part 6's oracle_bce/ (not rerun).
# Two jobs side by side (one per core); the second waits for the first's caches before fitting on them.
# Outputs under $O; the committed small files are scale/d<N>_s<seed>/{summary.json,trials.jsonl}.
set -e
cd "$(git rev-parse --show-toplevel 2>/dev/null || echo /work/main)"
O=${O:-/work/exp/probe}
P=results/vla_learning/rope_state_probe
PY=.venv/bin/python
mkdir -p "$O/scale"
fit() {  # fit N SEED
  [ -f "$O/scale/d$1_s$2/summary.json" ] && return 0  # resumable: a finished fit is kept
  $PY $P/probe.py --collect "$1" --gripper-bce --execute 10 --steps 20000 --seed "$2" --out "$O/scale/d$1_s$2" \
    > "$O/scale_d$1_s$2.log" 2>&1
}
cache() {  # cache N: collect (or extend a smaller cache to) N demonstrations, no fit; where probe.py looks
  [ -f "$O/scale/demos_$1.npz" ] && return 0
  $PY -c "import sys; sys.path.insert(0, '$P'); from pathlib import Path; import probe
probe.collect($1, Path('$O/scale/demos_$1.npz'), True)" > "$O/collect_$1.log" 2>&1
}
job_a() {
  cache 320; fit 320 0
  cache 640; fit 640 0; fit 640 1
}
wait_for() {  # wait_for CACHE: until job_a has written it (give up if job_a died without it)
  until [ -f "$1" ]; do kill -0 "$A" 2>/dev/null || { echo "job_a stopped before $1" >&2; exit 1; }; sleep 30; done
}
job_b() {
  fit 40 0; fit 40 1; fit 40 2
  wait_for "$O/scale/demos_320.npz"; fit 320 1; fit 320 2
  wait_for "$O/scale/demos_640.npz"; fit 640 2
}
job_a & A=$!
job_b; wait $A
# The training budget at 640 demonstrations: the same probe at 375 / 2,500 / 5,000 steps of batch 256 (96 k
# samples: what the pixel recipe's 3,000 steps of batch 32 see; then 0.64 M, 1.28 M; 20,000 steps: 5.1 M), two
# fit seeds each; files budget/d640_steps<k>_s<seed>/.
budget() {  # budget STEPS SEED
  [ -f "$O/budget/d640_steps$1_s$2/summary.json" ] && return 0
  $PY $P/probe.py --collect 640 --gripper-bce --execute 10 --steps "$1" --seed "$2" --out "$O/budget/d640_steps$1_s$2" \
    > "$O/budget_d640_steps$1_s$2.log" 2>&1
}
mkdir -p "$O/budget"
ln -sf "$O/scale/demos_640.npz" "$O/budget/demos_640.npz"  # probe.py reads OUT/../demos_640.npz
(budget 375 0; budget 2500 0; budget 5000 0) & (budget 375 1; budget 2500 1; budget 5000 1); wait
# Two more fit seeds at 640 demonstrations (their three fits spread from 13 to 23 of 30).
(fit 640 3) & (fit 640 4); wait
