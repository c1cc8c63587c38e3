#!/bin/bash
# Issue 13: ours-gt's continuation arrow bounded by ContinueTask's budget (GTPromptConfig.continuation_steps,
# default AugmentConfig.continue_steps = 60) against the earlier rule (shown until the oracle's subgoal
# tolerance is met, in practice to the end of the episode). The preset's ours' VLA (pi_base fine-tuned
# 500 steps at lr 3e-4, half nominal), Box Pickup validation split, 19 mismatched + 20 nominal starts.
# R: a Box preset run (collect, train_base, augment) at pipeline seed K, e.g.
#   topovla pipeline --config configs/pipeline/box_pickup.yaml --seed K --out R
# Counts: python ../box_ours_val_gripfix/summarize.py $O
. "$(cd "$(dirname "$0")" && pwd)/../box_val_env.sh"
K=${K:-0}; R=${R:-/work/exp/box_fresh/seed$K}; O=${O:-/work/exp/box_cont_budget/seed$K}
mkdir -p $O
[ -e $O/vla_preset/checkpoints/latest ] || $FT --data $R/collect/data $R/augment/data --output $O/vla_preset \
    --init-from $R/train_base --set train.seed=$K > $O/train_preset.log 2>&1
for N in ${@:-budget unbounded}; do
  case $N in
    budget) ARGS="" ;;                                               # the new default: 60 steps
    unbounded) ARGS="--set gt_prompts.continuation_steps=100000" ;;  # the earlier rule
    *) echo "unknown variant $N"; exit 2 ;;
  esac
  # shellcheck disable=SC2086
  [ -e $O/eval_mis_$N/results.json ] || $E --method ours-gt:$O/vla_preset --mismatch-prob 1.0 $ARGS \
      --out $O/eval_mis_$N > $O/eval_mis_$N.log 2>&1
done
[ -e $O/eval_nom_budget/results.json ] || $E --method ours-gt:$O/vla_preset --mismatch-prob 0.0 \
    --out $O/eval_nom_budget > $O/eval_nom_budget.log 2>&1
echo done > $O/done.txt
