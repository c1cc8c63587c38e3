#!/bin/bash
# Box Pickup, validation split: does ours' VLA keep pi_base's nominal skill when Algorithm 1's corrections
# hold the wrist's orientation (augment correction_rotation=hold) instead of turning it along the planned
# path? Same seed-0 collect / pi_base / augment settings as the pipeline preset; only that option differs.
set -e
cd /work/main
R=/work/exp/runs/box_pickup/seed0
O=/work/exp/box_hold
.venv/bin/topovla augment --task box_pickup --policy $R/train_base --out $O/augment/data --episodes 40 \
    --seed 10000 --resume --no-progress \
    --set image_size=[128,128] --set mismatch_prob=0.5 --set max_steps=120 --set perturb_every=20 \
    --set max_corrections_per_episode=2 --set num_candidates=4 --set correction_rotation=hold   # resumes instance by instance; a no-op once done
if [ ! -e $O/vla/checkpoints/latest ]; then
  .venv/bin/topovla train-vla --config configs/vla/cpu.yaml --data $R/collect/data $O/augment/data \
    --init-from $R/train_base --output $O/vla --overwrite \
    --set train.steps=500 --set train.lr=3.0e-4 --set train.warmup_steps=50 \
    --set data.nominal_share=0.5 --set data.stats=checkpoint
fi
E=".venv/bin/topovla evaluate --task box_pickup --trials 20 --split val --image-size 128 --workers 1 \
  --set gt_prompts.num_candidates=4 --set gt_prompts.correction_rotation=hold"
$E --method ours-gt:$O/vla --mismatch-prob 1.0 --out $O/eval_mis
$E --method ours-gt:$O/vla --mismatch-prob 0.0 --out $O/eval_nom
