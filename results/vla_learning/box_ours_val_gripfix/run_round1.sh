#!/bin/bash
# Box Pickup, validation split: ours' VLA fine-tuned on D_train after the gripper fix, two stats modes.
set -e
cd /work/main
R=/work/exp/runs/box_pickup/seed0
O=/work/exp/box_val2
for S in checkpoint widened; do
  if [ ! -e $O/vla_$S/checkpoints/latest ]; then
    .venv/bin/topovla train-vla --config configs/vla/cpu.yaml --data $R/collect/data $R/augment/data \
      --init-from $R/train_base --output $O/vla_$S --overwrite \
      --set train.steps=500 --set train.lr=3.0e-4 --set train.warmup_steps=50 \
      --set data.nominal_share=0.5 --set data.stats=$S
  fi
done
E=".venv/bin/topovla evaluate --task box_pickup --trials 20 --split val --image-size 128 --set gt_prompts.num_candidates=4 --workers 1"
for S in checkpoint widened; do
  $E --method ours-gt:$O/vla_$S --mismatch-prob 1.0 --out $O/eval_mis_$S
  $E --method ours-gt:$O/vla_$S --mismatch-prob 0.0 --out $O/eval_nom_$S
done
