#!/bin/bash
# The exact sequence behind README.md (R: Box preset seed 0's collect / train_base / augment, made with
#   topovla pipeline --config configs/pipeline/box_pickup.yaml --seed 0 --out R --only collect   (then train_base, augment)
set -e
cd "$(dirname "$0")"
R=${R:-/work/exp/box_ft/seed0}; O=${O:-/work/exp/box_bal}; export R O
bash run.sh checkpoint "balanced:--set model.loss_balance=prompt_kind"
bash run.sh "bal_p05:--set model.loss_balance=prompt_kind --set model.loss_balance_power=0.5"
bash run.sh "bal_p025:--set model.loss_balance=prompt_kind --set model.loss_balance_power=0.25"
bash run.sh "bal_p05_long:--set model.loss_balance=prompt_kind --set model.loss_balance_power=0.5 --set train.steps=2000 --set train.lr=1.0e-3 --set train.warmup_steps=100"
# pi_base itself on the nominal starts
topovla evaluate --task box_pickup --trials 20 --split val --image-size 128 --workers 1 --videos 0 \
    --method base:$R/train_base --mismatch-prob 0.0 --out $O/eval_nom_pibase
