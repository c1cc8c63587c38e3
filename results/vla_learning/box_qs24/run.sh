#!/bin/bash
# Quickstart recipe candidates (issue 13): pi_base with configs/vla/cpu.yaml on 12 / 24 Box Pickup demos,
# evaluated at 600 and 1000 steps of a 1000-step schedule on 50 validation nominal starts.
# Writes into $OUT (default /tmp/box_qs); results/vla_learning/box_qs{12,24}/ hold the small files.
set -e
cd "$(dirname "$0")/../../.."
OUT=${OUT:-/tmp/box_qs}
for n in 12 24; do
  .venv/bin/topovla collect --config configs/collect/quickstart.yaml --episodes $n --seed 0 \
    --image-size 128 128 --set env_kwargs.mismatch_prob=0.0 --out $OUT/data$n --resume --no-progress
  .venv/bin/python benchmarks/bench_vla_learning.py --task box_pickup --data $OUT/data$n \
    --out $OUT/d$n --eval-steps 600 1000 --set train.steps=1000 --trials 50
done
echo QS_DONE
