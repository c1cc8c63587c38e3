#!/bin/bash
# round 2: lower fine-tuning lr, longer
set -e
cd /work/main
R=/work/exp/runs/box_pickup/seed0
O=/work/exp/box_val2
for S in widened checkpoint; do
  V=lr1e4_$S
  if [ ! -e $O/vla_$V/checkpoints/latest ]; then
    .venv/bin/topovla train-vla --config configs/vla/cpu.yaml --data $R/collect/data $R/augment/data \
      --init-from $R/train_base --output $O/vla_$V --overwrite \
      --set train.steps=1000 --set train.lr=1.0e-4 --set train.warmup_steps=50 \
      --set data.nominal_share=0.5 --set data.stats=$S
  fi
  E=".venv/bin/topovla evaluate --task box_pickup --trials 20 --split val --image-size 128 --set gt_prompts.num_candidates=4 --workers 1"
  $E --method ours-gt:$O/vla_$V --mismatch-prob 0.0 --out $O/eval_nom_$V
  $E --method ours-gt:$O/vla_$V --mismatch-prob 1.0 --out $O/eval_mis_$V
done
