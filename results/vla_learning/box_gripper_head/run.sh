#!/bin/bash
# Box Pickup, validation split: the grippers as a classification head (model.gripper_dims=[6,13]) instead
# of flow dims. pi_base retrained with the head (the preset's recipe otherwise: configs/vla/cpu.yaml, 1,000
# steps, seed-0 D_nominal), then ours' VLA fine-tuned from it on the orientation-holding corrections of
# ../box_hold_rotation/ (500 steps, lr 3e-4, half of every batch nominal, pi_base's statistics), evaluated
# as pi_base on 20 nominal starts and as ours-gt on the same 20 nominal + 20 mismatched seeds as there.
# TOPOVLA: the command to run (default .venv/bin/topovla).
set -e
cd "$(dirname "$0")/../../.."
T=${TOPOVLA:-.venv/bin/topovla}
R=/work/exp/runs/box_pickup/seed0
O=/work/exp/box_gripper
H=/work/exp/box_hold/augment/data
[ -e $O/base/checkpoints/latest ] || $T train-vla --config configs/vla/cpu.yaml --data $R/collect/data \
  --output $O/base --overwrite --set train.steps=1000 --set 'model.gripper_dims=[6,13]'
[ -e $O/vla/checkpoints/latest ] || $T train-vla --config configs/vla/cpu.yaml --data $R/collect/data $H \
  --init-from $O/base --output $O/vla --overwrite \
  --set train.steps=500 --set train.lr=3.0e-4 --set train.warmup_steps=50 --set data.nominal_share=0.5
E="$T evaluate --task box_pickup --trials 20 --split val --image-size 128 --workers 1 \
  --set gt_prompts.num_candidates=4 --set gt_prompts.correction_rotation=hold"
[ -e $O/eval_mis/results.json ] || $E --method ours-gt:$O/vla --mismatch-prob 1.0 --out $O/eval_mis
[ -e $O/eval_nom/results.json ] || $E --method ours-gt:$O/vla --mismatch-prob 0.0 --out $O/eval_nom
[ -e $O/eval_base_nom/results.json ] || $E --method base:$O/base --mismatch-prob 0.0 --out $O/eval_base_nom
