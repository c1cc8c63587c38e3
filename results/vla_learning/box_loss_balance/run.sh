#!/bin/bash
# Issue 13: ours' VLA on Box Pickup, validation split, the preset's fine-tune vs loss_balance=prompt_kind.
# Same data and protocol as results/vla_learning/box_ours_val_gripfix (Box preset seed 0 collect/train_base/augment).
set -e
cd "$(git rev-parse --show-toplevel 2>/dev/null || echo /work/main)"
R=${R:-/work/exp/box_ft/seed0}  # the Box preset seed-0 run (collect, train_base, augment)
O=${O:-/work/exp/box_bal}  # outputs (checkpoints stay there)
train() {  # name, extra --set args
  local N=$1; shift
  if [ ! -e $O/vla_$N/checkpoints/latest ]; then
    .venv/bin/topovla train-vla --config configs/vla/cpu.yaml --data $R/collect/data $R/augment/data \
      --init-from $R/train_base --output $O/vla_$N --overwrite \
      --set train.steps=500 --set train.lr=3.0e-4 --set train.warmup_steps=50 \
      --set data.nominal_share=0.5 "$@" > $O/train_$N.log 2>&1
  fi
}
E=".venv/bin/topovla evaluate --task box_pickup --trials 20 --split val --image-size 128 --set gt_prompts.num_candidates=4 --workers 1 --videos 0"
evalboth() {
  local N=$1
  [ -e $O/eval_nom_$N/results.json ] || $E --method ours-gt:$O/vla_$N --mismatch-prob 0.0 --out $O/eval_nom_$N > $O/eval_nom_$N.log 2>&1
  [ -e $O/eval_mis_$N/results.json ] || $E --method ours-gt:$O/vla_$N --mismatch-prob 1.0 --out $O/eval_mis_$N > $O/eval_mis_$N.log 2>&1
}
for spec in "$@"; do
  N=${spec%%:*}; ARGS=${spec#*:}
  if [ "$N" = "$spec" ]; then ARGS=""; fi
  train $N $ARGS
  evalboth $N
  echo "$N done" >> $O/done.txt
done
