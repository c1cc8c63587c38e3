#!/bin/bash
# Cable Threading, validation split: ours' VLA (the preset's fine-tune of pi_base on D_train) with
# Algorithm 1's corrections as in the preset (planned rotation: the right wrist turns 10-20 nominal std)
# and with correction_rotation=hold; pi_base beside them. Seed-0 collect / train_base / augment settings.
set -e
cd /work/main
R=/work/exp/runs/cable_threading/seed0
O=/work/exp/cable_hold
.venv/bin/topovla augment --task cable_threading --policy $R/train_base --out $O/augment/data --episodes 10 \
  --seed 10000 --resume --no-progress \
  --set image_size=[128,128] --set max_steps=120 --set perturb_every=15 --set max_corrections_per_episode=3 \
  --set correction_rotation=hold
if [ ! -e $O/vla/checkpoints/latest ]; then
  .venv/bin/topovla train-vla --config configs/vla/cpu.yaml --data $R/collect/data $O/augment/data \
    --init-from $R/train_base --output $O/vla --overwrite \
    --set train.steps=500 --set train.lr=3.0e-4 --set train.warmup_steps=50 --set data.nominal_share=0.5
fi
E=".venv/bin/topovla evaluate --task cable_threading --trials 40 --split val --image-size 128 --workers 1 \
  --set gt_prompts.num_candidates=4"
$E --method ours-gt:$O/vla --set gt_prompts.correction_rotation=hold --out $O/eval_hold
$E --method ours-gt:$R/train_vla --out $O/eval_planned
$E --method base:$R/train_base --out $O/eval_base
