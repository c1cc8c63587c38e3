#!/bin/bash
# Issue 13: D_cont episodes that go on past the next subgoal with the task's oracle to the end of the task
# (`augment.continue_to: end`: both arms through insert, close and lift, unprompted past the subgoal),
# then the Box preset's fine-tune of pi_base (500 steps, lr 3e-4, half nominal, widened statistics; as
# ../box_idle_arm/run.sh) and ours-gt on validation seeds 100000-100019, 19 mismatched + 20 nominal starts.
# R: a Box preset run at pipeline seed K with collect and train_base (copied here; augment is re-run with
# the option). Counts: python ../box_ours_val_gripfix/summarize.py $O
# X: more augment options, e.g. X="--set augment.idle_arm=subgoal" O=/work/exp/box_cont_end_idle/seed$K
. "$(cd "$(dirname "$0")" && pwd)/../box_val_env.sh"
K=${K:-0}; R=${R:-/work/exp/box_fresh/seed$K}; O=${O:-/work/exp/box_cont_end/seed$K}
mkdir -p $O/run
for s in collect train_base; do [ -e $O/run/$s ] || cp -r $R/$s $O/run/$s; done
$T pipeline --config configs/pipeline/box_pickup.yaml --seed $K --out $O/run --set augment.continue_to=end ${X:-} \
    --only augment > $O/augment.log 2>&1
ft_eval $O $O/run $K $O/run/augment/data
echo done > $O/done.txt
