#!/bin/bash
# As run.sh's fine-tune, on the preset's corrections (planned rotation, seed-0 augment) instead of the
# orientation-holding ones, from the same gripper-head pi_base; ours-gt planned with the same rotation.
set -e
cd "$(dirname "$0")/../../.."
T=${TOPOVLA:-.venv/bin/topovla}
R=/work/exp/runs/box_pickup/seed0
O=/work/exp/box_gripper
[ -e $O/base/checkpoints/latest ] || { echo "run run.sh first (it trains $O/base)"; exit 1; }
[ -e $O/vla_planned/checkpoints/latest ] || $T train-vla --config configs/vla/cpu.yaml \
  --data $R/collect/data $R/augment/data --init-from $O/base --output $O/vla_planned --overwrite \
  --set train.steps=500 --set train.lr=3.0e-4 --set train.warmup_steps=50 --set data.nominal_share=0.5
E="$T evaluate --task box_pickup --trials 20 --split val --image-size 128 --workers 1 \
  --set gt_prompts.num_candidates=4 --set gt_prompts.correction_rotation=planned"
[ -e $O/eval_mis_planned/results.json ] || $E --method ours-gt:$O/vla_planned --mismatch-prob 1.0 --out $O/eval_mis_planned
[ -e $O/eval_nom_planned/results.json ] || $E --method ours-gt:$O/vla_planned --mismatch-prob 0.0 --out $O/eval_nom_planned
