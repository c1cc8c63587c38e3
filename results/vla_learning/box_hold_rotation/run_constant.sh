#!/bin/bash
# Box Pickup, validation split: ours' VLA fine-tuned with data.stats=widened_constant (only the dimensions
# pi_base saw constant, its grippers, take D_train's spread), on the preset's corrections (planned
# rotation, seed-0 augment) and on the orientation-holding ones of run.sh.
set -e
cd /work/main
R=/work/exp/runs/box_pickup/seed0
O=/work/exp/box_hold
for V in planned hold; do
  A=$R/augment/data; G=planned
  if [ $V = hold ]; then A=$O/augment/data; G=hold; fi
  if [ ! -e $O/vla_const_$V/checkpoints/latest ]; then
    .venv/bin/topovla train-vla --config configs/vla/cpu.yaml --data $R/collect/data $A \
      --init-from $R/train_base --output $O/vla_const_$V --overwrite \
      --set train.steps=500 --set train.lr=3.0e-4 --set train.warmup_steps=50 \
      --set data.nominal_share=0.5 --set data.stats=widened_constant
  fi
  E=".venv/bin/topovla evaluate --task box_pickup --trials 20 --split val --image-size 128 --workers 1 \
    --set gt_prompts.num_candidates=4 --set gt_prompts.correction_rotation=$G"
  $E --method ours-gt:$O/vla_const_$V --mismatch-prob 0.0 --out $O/eval_nom_const_$V
  $E --method ours-gt:$O/vla_const_$V --mismatch-prob 1.0 --out $O/eval_mis_const_$V
done
