#!/bin/bash
# Rope Pulling pi_base on 40 image demonstrations of the state-feedback expert (issue 13;
# results/vla_learning/rope_state_probe/reactive.py) instead of the scripted oracle: the Rope preset's
# collect settings (128 px, seeds 0-39), configs/vla/cpu.yaml, 3,000 steps, 50 validation nominal starts
# (seeds 100000-100049). The scripted-oracle twin is ../rope_cpu40. Writes into $OUT (default /tmp/rope_reactive40).
set -e
cd "$(dirname "$0")/../../.."
OUT=${OUT:-/tmp/rope_reactive40}
.venv/bin/python results/vla_learning/rope_state_probe/reactive.py --collect-to "$OUT/data" --episodes 40 --seed 0
.venv/bin/python benchmarks/bench_vla_learning.py --task rope_pulling --data "$OUT/data" --out "$OUT/curve" \
  --eval-steps 3000 --set train.steps=3000 --trials 50
