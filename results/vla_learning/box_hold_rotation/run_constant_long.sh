#!/bin/bash
# Box Pickup, validation split: the gripper at a sane scale, learned with more steps. As run_constant.sh's
# hold variant (orientation-holding corrections, data.stats=widened_constant), fine-tuned 2,000 steps
# instead of 500; its checkpoints at 1,000 and 2,000 steps evaluated as ours-gt on the same 20 + 20 seeds.
set -e
cd /work/main
R=/work/exp/runs/box_pickup/seed0
O=/work/exp/box_hold
if [ ! -e $O/vla_const_hold_long/checkpoints/step_0002000 ]; then
  .venv/bin/topovla train-vla --config configs/vla/cpu.yaml --data $R/collect/data $O/augment/data \
    --init-from $R/train_base --output $O/vla_const_hold_long --overwrite \
    --set train.steps=2000 --set train.lr=3.0e-4 --set train.warmup_steps=50 \
    --set data.nominal_share=0.5 --set data.stats=widened_constant
fi
E=".venv/bin/topovla evaluate --task box_pickup --trials 20 --split val --image-size 128 --workers 1 \
  --set gt_prompts.num_candidates=4 --set gt_prompts.correction_rotation=hold"
for S in 0001000 0002000; do
  C=$O/vla_const_hold_long/checkpoints/step_$S
  [ -e $O/eval_mis_const_hold_$S/results.json ] || $E --method ours-gt:$C --mismatch-prob 1.0 --out $O/eval_mis_const_hold_$S
  [ -e $O/eval_nom_const_hold_$S/results.json ] || $E --method ours-gt:$C --mismatch-prob 0.0 --out $O/eval_nom_const_hold_$S
done
