#!/bin/bash
# Issue 13: ours' VLA trained from scratch on D_train with pi_base's budget (1,000 steps, the recipe's lr), as
# PEEK's D_train VLA is, instead of fine-tuning pi_base 500 steps. Box Pickup, validation split, ours-gt.
# R: a Box preset run (collect, train_base, augment), e.g. pipeline seed 2 at the fresh-scene code:
#   topovla pipeline --config configs/pipeline/box_pickup.yaml --seed 2 --out R
# Variants (arguments; default "uniform share05"): "uniform" samples D_train uniformly (PEEK (D_train)'s
# recipe); "share05" keeps half of every batch nominal (as the preset's train_vla); "share05_2k" the same for
# 2,000 steps; "preset" is the preset's own train_vla (pi_base fine-tuned 500 steps at lr 3e-4, half nominal);
# "pibase" evaluates pi_base itself on the nominal starts. Counts: python ../box_ours_val_gripfix/summarize.py $O
set -e
cd "$(git rev-parse --show-toplevel 2>/dev/null || echo /work/main)"
R=${R:-/work/exp/box_fresh/seed2}; O=${O:-/work/exp/box_scratch/seed2}; K=${K:-2}
mkdir -p $O
T=.venv/bin/topovla
E="$T evaluate --task box_pickup --trials 20 --split val --image-size 128 --set gt_prompts.num_candidates=4 --workers 1 --videos 0"
SCRATCH="--set train.steps=1000 --set train.seed=$K"  # train.seed: the preset's train_* seed at pipeline seed K
for N in ${@:-uniform share05}; do
  case $N in
    uniform) ARGS="$SCRATCH" ;;
    share05) ARGS="$SCRATCH --set data.nominal_share=0.5" ;;
    share05_2k) ARGS="$SCRATCH --set data.nominal_share=0.5 --set train.steps=2000" ;;
    preset) ARGS="--init-from $R/train_base --set train.steps=500 --set train.lr=3.0e-4 --set train.warmup_steps=50
      --set data.nominal_share=0.5 --set train.seed=$K" ;;
    pibase)
      [ -e $O/eval_nom_pibase/results.json ] || $E --method base:$R/train_base --mismatch-prob 0.0 \
          --out $O/eval_nom_pibase > $O/eval_nom_pibase.log 2>&1
      continue ;;
    *) echo "unknown variant $N"; exit 2 ;;
  esac
  # shellcheck disable=SC2086
  [ -e $O/vla_$N/checkpoints/latest ] || $T train-vla --config configs/vla/cpu.yaml \
      --data $R/collect/data $R/augment/data --output $O/vla_$N --overwrite $ARGS > $O/train_$N.log 2>&1
  [ -e $O/eval_nom_$N/results.json ] || $E --method ours-gt:$O/vla_$N --mismatch-prob 0.0 --out $O/eval_nom_$N > $O/eval_nom_$N.log 2>&1
  [ -e $O/eval_mis_$N/results.json ] || $E --method ours-gt:$O/vla_$N --mismatch-prob 1.0 --out $O/eval_mis_$N > $O/eval_mis_$N.log 2>&1
done
echo done > $O/done.txt
