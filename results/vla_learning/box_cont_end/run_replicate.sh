#!/bin/bash
# A second fine-tune of each seed's cell (train.seed K+10 instead of K; the same D_train from run.sh, the
# same evaluation): O/seedK/r2/{vla,eval_mis,eval_nom}. Needs run.sh's augment.
. "$(cd "$(dirname "$0")" && pwd)/../box_val_env.sh"
K=${K:-0}; O=${O:-/work/exp/box_cont_end/seed$K}; D=$O/r2
mkdir -p $D
[ -e $D/vla/checkpoints/latest ] || $FT --data $O/run/collect/data $O/run/augment/data --output $D/vla \
    --init-from $O/run/train_base --set train.seed=$((K + 10)) --set data.stats=widened > $D/train.log 2>&1
[ -e $D/eval_mis/results.json ] || $E --method ours-gt:$D/vla --mismatch-prob 1.0 --out $D/eval_mis > $D/eval_mis.log 2>&1
[ -e $D/eval_nom/results.json ] || $E --method ours-gt:$D/vla --mismatch-prob 0.0 --out $D/eval_nom > $D/eval_nom.log 2>&1
