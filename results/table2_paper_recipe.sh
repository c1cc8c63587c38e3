#!/bin/bash
# Table II for the VLM trained as the paper says (D_train only, no simulator-labelled configurations) for
# one reported pipeline run: the run's collect / train_base / augment stages are linked in, and train_vlm
# and eval_vlm re-run with train_vlm.hv_configurations=null. Writes <out>/table2.{json,md}, committed as
# results/<task>/seed<k>/table2_paper.{json,md}.
#   bash results/table2_paper_recipe.sh box_pickup 0 <the run's --out folder> <out folder>
# (TOPOVLA: the topovla command to run, default .venv/bin/topovla)
set -euo pipefail
task=$1; seed=$2; run=$3; out=$4
mkdir -p "$out"
for s in collect train_base augment; do [ -e "$out/$s" ] || ln -s "$(realpath "$run/$s")" "$out/$s"; done
"${TOPOVLA:-.venv/bin/topovla}" pipeline --config "configs/pipeline/$task.yaml" --seed "$seed" --out "$out" --jobs 1 \
  --set train_vlm.hv_configurations=null --only train_vlm --only eval_vlm
