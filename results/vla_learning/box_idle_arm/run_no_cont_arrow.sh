#!/bin/bash
# ours-gt without the continuation arrow (gt_prompts.continuation_steps=0: no prompt once h* is regained)
# on the preset's VLAs (both training runs of each seed): does the arrow that leads the right arm to its
# pre-grasp make it reach its handle before the left arm? Validation mismatched starts, as run.sh.
. "$(cd "$(dirname "$0")" && pwd)/../box_val_env.sh"
K=${K:-0}; O=${O:-/work/exp/nocont_arrow/seed$K}
mkdir -p $O
for V in r1:/work/exp/box_finetune_stats/seed$K/vla_widened r2:/work/exp/box_idle_arm/seed$K/hold_r2/vla; do
  N=${V%%:*}; P=${V#*:}
  [ -e $O/eval_mis_$N/results.json ] || $E --method ours-gt:$P --mismatch-prob 1.0 \
      --set gt_prompts.continuation_steps=0 --out $O/eval_mis_$N > $O/eval_mis_$N.log 2>&1
done
