#!/bin/bash
# Cable Threading, validation split: ours' VLA fine-tuned on D_nominal + the orientation-holding
# corrections only (no continuations: all 12 of them are the IK fallback), as run.sh otherwise.
set -e
cd /work/main
R=/work/exp/runs/cable_threading/seed0
O=/work/exp/cable_hold
if [ ! -e $O/vla_nocont/checkpoints/latest ]; then
  .venv/bin/topovla train-vla --config configs/vla/cpu.yaml --data $R/collect/data $O/augment/data \
    --init-from $R/train_base --output $O/vla_nocont --overwrite \
    --set train.steps=500 --set train.lr=3.0e-4 --set train.warmup_steps=50 --set data.nominal_share=0.5 \
    --set 'data.sources=[nominal,correction]'
fi
.venv/bin/topovla evaluate --task cable_threading --trials 40 --split val --image-size 128 --workers 1 \
  --set gt_prompts.num_candidates=4 --set gt_prompts.correction_rotation=hold \
  --method ours-gt:$O/vla_nocont --out $O/eval_hold_nocont
