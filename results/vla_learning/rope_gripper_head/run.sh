#!/bin/bash
# Rope Pulling pi_base from pixels with the grippers as a classification head (model.gripper_dims=[6,13]),
# against the recipe as committed (the flow head for every dim) on the same 40 oracle demonstrations:
# the pixel twin of the state probe's --gripper-bce (../rope_state_probe/, "sixth session"). The Rope preset's
# collect settings (128 px, seeds 0-39), configs/vla/cpu.yaml, 3,000 steps, 50 validation nominal starts
# (seeds 100000-100049); the two trainings run side by side on two cores. Writes into $OUT.
set -e
cd "$(dirname "$0")/../../.."
OUT=${OUT:-/tmp/rope_gripper_head}
.venv/bin/topovla collect --config configs/collect/rope_pulling.yaml --episodes 40 --seed 0 --image-size 128 128 \
  --out "$OUT/data" --resume --no-progress
B=".venv/bin/python benchmarks/bench_vla_learning.py --task rope_pulling --data $OUT/data --eval-steps 3000 --set train.steps=3000 --trials 50"
$B --out "$OUT/flow" > "$OUT/flow.log" 2>&1 &
$B --out "$OUT/bce" --set 'model.gripper_dims=[6,13]' > "$OUT/bce.log" 2>&1
wait
