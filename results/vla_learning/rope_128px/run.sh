#!/bin/bash
# Rope Pulling pi_base at the camera's full 128 px (the recipe's 96 px makes the rope 1-2 px wide); the
# rest as rope_cpu40 (the same 40 seed-0 demonstrations, 3,000 steps, 50 validation trials).
set -e
cd /work/main
.venv/bin/python benchmarks/bench_vla_learning.py --task rope_pulling \
  --data /work/exp/runs/rope_pulling/seed0/collect/data --out /work/exp/runs/rope_128px \
  --set train.steps=3000 --set model.image_size=128 --eval-steps 3000 --trials 50 --image-size 128
