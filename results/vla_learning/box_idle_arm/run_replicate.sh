#!/bin/bash
# A second fine-tune of each cell (train.seed K+10 instead of K; same data, same evaluation) for both
# corrections: `hold` (the preset's D_corr, R=/work/exp/box_fresh/seedK) and `subgoal` (run.sh's).
# Outputs O/seedK/{hold,subgoal}_r2/{vla,eval_mis,eval_nom}. Needs run.sh's augment for `subgoal`.
. "$(cd "$(dirname "$0")" && pwd)/../box_val_env.sh"
K=${K:-0}; R=${R:-/work/exp/box_fresh/seed$K}; O=${O:-/work/exp/box_idle_arm/seed$K}
for V in ${@:-hold subgoal}; do
  A=$R/augment/data; [ $V = subgoal ] && A=$O/run/augment/data
  ft_eval $O/${V}_r2 $R $((K + 10)) $A
done
