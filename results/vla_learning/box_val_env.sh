# Sourced by the Box Pickup validation experiment scripts here (issue 13): the repo root as working
# directory, the CLI, the Box preset's fine-tune of ours' VLA from pi_base (FT: 500 steps, lr 3e-4, half of
# every batch nominal; append --data, --output, --init-from, train.seed and data.stats) and the one
# evaluation they all use (E: ours-gt on validation seeds 100000-100019, 128 px, one worker; append
# --method, --mismatch-prob and --out), and ft_eval, the two together.
set -e
cd "$(git rev-parse --show-toplevel 2>/dev/null || echo /work/main)"
T=.venv/bin/topovla
E="$T evaluate --task box_pickup --trials 20 --split val --image-size 128 --set gt_prompts.num_candidates=4 --workers 1 --videos 0"
FT="$T train-vla --config configs/vla/cpu.yaml --overwrite --set train.steps=500 --set train.lr=3.0e-4 \
    --set train.warmup_steps=50 --set data.nominal_share=0.5"

# ft_eval OUT RUN SEED AUGMENT_DATA: the fine-tune above of RUN's pi_base on RUN's D_nominal + AUGMENT_DATA
# (train.seed SEED, widened statistics) into OUT/vla, then E on mismatched and nominal starts (OUT/eval_mis,
# OUT/eval_nom); each step skipped where its output exists.
ft_eval() {
  local out=$1 run=$2 seed=$3 aug=$4
  mkdir -p $out
  [ -e $out/vla/checkpoints/latest ] || $FT --data $run/collect/data $aug --output $out/vla \
      --init-from $run/train_base --set train.seed=$seed --set data.stats=widened > $out/train.log 2>&1
  [ -e $out/eval_mis/results.json ] || $E --method ours-gt:$out/vla --mismatch-prob 1.0 --out $out/eval_mis > $out/eval_mis.log 2>&1
  [ -e $out/eval_nom/results.json ] || $E --method ours-gt:$out/vla --mismatch-prob 0.0 --out $out/eval_nom > $out/eval_nom.log 2>&1
}
