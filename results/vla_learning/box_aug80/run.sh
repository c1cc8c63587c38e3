#!/bin/bash
# Issue 13: does more Algorithm 1 data make ours' lift after a correction robust? Box Pickup, validation split.
# R: a Box preset run (collect, train_base, augment, train_vla), here pipeline seed 2 at the fresh-scene code:
#   topovla pipeline --config configs/pipeline/box_pickup.yaml --seed 2 --out R
# The preset's augment (40 instances, seed 12000 at pipeline seed 2) is extended to 80 instances by resuming a
# copy of it (instance i resets with seed + i, so the first 40 are the preset's own); ours' VLA is then
# fine-tuned exactly as the preset's train_vla (500 steps, lr 3e-4, half nominal) on D_nominal + the 80.
# Both VLAs and pi_base are evaluated as in ../box_loss_balance (ours-gt, seeds 100000-100019).
set -e
cd "$(git rev-parse --show-toplevel 2>/dev/null || echo /work/main)"
R=${R:-/work/exp/box_fresh/seed2}; O=${O:-/work/exp/box_aug80}; N=${N:-80}
mkdir -p $O
T=.venv/bin/topovla
E="$T evaluate --task box_pickup --trials 20 --split val --image-size 128 --set gt_prompts.num_candidates=4 --workers 1 --videos 0"
evalboth() {  # name, VLA checkpoint: ours-gt on the nominal and the mismatched validation starts
  local N=$1 V=$2
  [ -e $O/eval_nom_$N/results.json ] || $E --method ours-gt:$V --mismatch-prob 0.0 --out $O/eval_nom_$N > $O/eval_nom_$N.log 2>&1
  [ -e $O/eval_mis_$N/results.json ] || $E --method ours-gt:$V --mismatch-prob 1.0 --out $O/eval_mis_$N > $O/eval_mis_$N.log 2>&1
}
# pi_base on the nominal validation starts
[ -e $O/eval_nom_pibase/results.json ] || $E --method base:$R/train_base --mismatch-prob 0.0 --out $O/eval_nom_pibase > $O/eval_nom_pibase.log 2>&1
# Algorithm 1 extended to N instances (waits for R's augment stage when R is still running)
until grep -qs '"status": "done"' $R/augment/_stage.json; do sleep 30; done
if [ ! -e $O/aug$N.done ]; then
  [ -e $O/aug$N ] || cp -r $R/augment/data $O/aug$N
  .venv/bin/python - "$R" "$O/aug$N.yaml" <<'PY'
import sys, yaml
from topovla_ms.splits import apply_pipeline_seed
r, out = sys.argv[1:]
cfg = yaml.safe_load(open(f"{r}/pipeline_config.yaml"))
sec = apply_pipeline_seed("augment", dict(cfg["augment"]), cfg["seed"])
yaml.safe_dump({"task": cfg["task"], **sec, "policy": f"{r}/train_base"}, open(out, "w"))
PY
  $T augment --config $O/aug$N.yaml --out $O/aug$N --episodes $N --resume --no-progress > $O/aug$N.log 2>&1
  touch $O/aug$N.done
fi
if [ ! -e $O/vla_aug$N/checkpoints/latest ]; then
  $T train-vla --config configs/vla/cpu.yaml --data $R/collect/data $O/aug$N \
    --init-from $R/train_base --output $O/vla_aug$N --overwrite \
    --set train.steps=500 --set train.lr=3.0e-4 --set train.warmup_steps=50 --set data.nominal_share=0.5 \
    > $O/train_aug$N.log 2>&1
fi
evalboth aug$N $O/vla_aug$N
# the preset's own ours' VLA (R's train_vla) on the same starts
until grep -qs '"status": "done"' $R/train_vla/_stage.json; do sleep 30; done
evalboth preset40 $R/train_vla
echo done > $O/done.txt
