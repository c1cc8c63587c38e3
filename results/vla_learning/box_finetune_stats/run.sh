#!/bin/bash
# Issue 13: the preset's fine-tune of pi_base (500 steps, lr 3e-4, half nominal) with other normalisation
# statistics. Under pi_base's (the preset's `data.stats: checkpoint`) Algorithm 1's corrections are targets
# of 10-2,000 standard deviations and ours' VLA corrects slowly (h* at a median of 50-170 steps on
# validation starts, against 30 for a VLA trained from scratch on D_train). Variants: "widened" (pi_base's
# statistics widened to D_train's spread where that is larger), "data" (recomputed on D_train).
# Box Pickup, validation split, ours-gt, 19 mismatched + 20 nominal starts.
# R: a Box preset run (collect, train_base, augment) at pipeline seed K. Counts: python ../box_ours_val_gripfix/summarize.py $O
. "$(cd "$(dirname "$0")" && pwd)/../box_val_env.sh"
K=${K:-0}; R=${R:-/work/exp/box_fresh/seed$K}; O=${O:-/work/exp/box_finetune_stats/seed$K}
mkdir -p $O
for N in ${@:-widened data}; do
  [ -e $O/vla_$N/checkpoints/latest ] || $FT --data $R/collect/data $R/augment/data --output $O/vla_$N \
      --init-from $R/train_base --set train.seed=$K --set data.stats=$N > $O/train_$N.log 2>&1
  [ -e $O/eval_mis_$N/results.json ] || $E --method ours-gt:$O/vla_$N --mismatch-prob 1.0 --out $O/eval_mis_$N > $O/eval_mis_$N.log 2>&1
  [ -e $O/eval_nom_$N/results.json ] || $E --method ours-gt:$O/vla_$N --mismatch-prob 0.0 --out $O/eval_nom_$N > $O/eval_nom_$N.log 2>&1
done
echo done > $O/done.txt
