#!/bin/bash
# Box Pickup, validation split: ours' VLA fine-tuned on D_nominal + the orientation-holding corrections
# only (no continuations), pi_base's statistics; as run.sh otherwise (Cable's best recipe, ../cable_hold_rotation/).
set -e
cd /work/main
R=/work/exp/runs/box_pickup/seed0
O=/work/exp/box_hold
if [ ! -e $O/vla_nocont/checkpoints/latest ]; then
  .venv/bin/topovla train-vla --config configs/vla/cpu.yaml --data $R/collect/data $O/augment/data \
    --init-from $R/train_base --output $O/vla_nocont --overwrite \
    --set train.steps=500 --set train.lr=3.0e-4 --set train.warmup_steps=50 --set data.nominal_share=0.5 \
    --set 'data.sources=[nominal,correction]'
fi
E=".venv/bin/topovla evaluate --task box_pickup --trials 20 --split val --image-size 128 --workers 1 \
  --set gt_prompts.num_candidates=4 --set gt_prompts.correction_rotation=hold"
$E --method ours-gt:$O/vla_nocont --mismatch-prob 1.0 --out $O/eval_mis_hold_nocont
$E --method ours-gt:$O/vla_nocont --mismatch-prob 0.0 --out $O/eval_nom_hold_nocont
