#!/bin/bash
# Re-run of the Box Pickup rows that `augment.continue_to: end` changes (issue 13; chosen on the
# validation split, results/vla_learning/box_cont_end/): D_train changes, so Algorithm 1, ours' VLM (and
# Table II), ours' VLA and PEEK (D_train) are regenerated; base is evaluated beside them as the check
# (its 50 trials must end exactly as in the committed run, results/replace_method.py). Per pipeline seed
# K, on a copy of the committed run's collect and train_base (R); VLM_TABLE= (empty) leaves Table II's
# eval_vlm for a later call:
#   K=0 bash results/box_pickup/rerun_continue_to_end.sh
#   python results/replace_method.py --run results/box_pickup/seed$K --eval $O/evaluate \
#       --replace ours --replace ours-noprompt --replace ours-gt --replace peek-train --check base
set -e
cd "$(git rev-parse --show-toplevel 2>/dev/null || echo /work/main)"
K=${K:-0}; R=${R:-/work/exp/box_fresh/seed$K}; O=${O:-/work/exp/box_contend_test/seed$K}
# Algorithm 1 with continue_to: end at this seed where the validation experiment ran it (same stage key)
A=${A:-/work/exp/box_cont_end/seed$K/run/augment}
mkdir -p $O
for s in collect train_base; do [ -e $O/$s ] || cp -r $R/$s $O/$s; done
[ -e $O/augment ] || [ ! -e $A/_stage.json ] || cp -r $A $O/augment
.venv/bin/topovla pipeline --config configs/pipeline/box_pickup.yaml --seed $K --out $O \
    --set augment.continue_to=end --set 'evaluate.methods=[base, peek-train, ours, ours-noprompt, ours-gt]' \
    --only collect --only train_base --only augment --only train_vlm ${VLM_TABLE---only eval_vlm} --only train_vla \
    --only train_peek_vlm_dtrain --only train_peek_vla_dtrain --only evaluate > $O/pipeline.log 2>&1
echo done > $O/done.txt
