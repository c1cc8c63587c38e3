#!/bin/bash
# Rope Pulling pi_base on 160 image demonstrations (issue 13): configs/vla/cpu.yaml, 3,000 steps, evaluated
# on 50 validation nominal starts (seeds 100000-100049). Writes into $OUT (default /tmp/rope_d160).
set -e
cd "$(dirname "$0")/../../.."
OUT=${OUT:-/tmp/rope_d160}
.venv/bin/topovla collect --config configs/collect/rope_pulling.yaml --episodes 160 --image-size 128 128 \
  --seed 0 --out "$OUT/data" --resume --no-progress
.venv/bin/python benchmarks/bench_vla_learning.py --task rope_pulling --data "$OUT/data" --out "$OUT/curve" \
  --eval-steps 3000 --set train.steps=3000 --trials 50
