#!/bin/bash
# round 3: controls. nomonly: fine-tune on D_nominal alone (same schedule); nocont: D_nominal + corrections only
set -e
cd /work/main
R=/work/exp/runs/box_pickup/seed0
O=/work/exp/box_val2
T="--set train.steps=500 --set train.lr=3.0e-4 --set train.warmup_steps=50"
E=".venv/bin/topovla evaluate --task box_pickup --trials 20 --split val --image-size 128 --set gt_prompts.num_candidates=4 --workers 1"
[ -e $O/vla_nomonly/checkpoints/latest ] || .venv/bin/topovla train-vla --config configs/vla/cpu.yaml --data $R/collect/data \
   --init-from $R/train_base --output $O/vla_nomonly --overwrite $T
$E --method ours-gt:$O/vla_nomonly --mismatch-prob 0.0 --out $O/eval_nom_nomonly
[ -e $O/vla_nocont/checkpoints/latest ] || .venv/bin/topovla train-vla --config configs/vla/cpu.yaml --data $R/collect/data $R/augment/data \
   --init-from $R/train_base --output $O/vla_nocont --overwrite $T --set data.nominal_share=0.5 --set 'data.sources=[nominal,correction]'
$E --method ours-gt:$O/vla_nocont --mismatch-prob 0.0 --out $O/eval_nom_nocont
$E --method ours-gt:$O/vla_nocont --mismatch-prob 1.0 --out $O/eval_mis_nocont
