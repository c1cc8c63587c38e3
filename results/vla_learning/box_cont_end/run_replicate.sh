#!/bin/bash
# A second fine-tune of each seed's cell (train.seed K+10 instead of K; the same D_train from run.sh, the
# same evaluation): O/seedK/r2/{vla,eval_mis,eval_nom}. Needs run.sh's augment.
. "$(cd "$(dirname "$0")" && pwd)/../box_val_env.sh"
K=${K:-0}; O=${O:-/work/exp/box_cont_end/seed$K}
ft_eval $O/r2 $O/run $((K + 10)) $O/run/augment/data
