# Sourced by the Box Pickup validation experiment scripts here (issue 13): the repo root as working
# directory, the CLI, the Box preset's fine-tune of ours' VLA from pi_base (FT: 500 steps, lr 3e-4, half of
# every batch nominal; append --data, --output, --init-from, train.seed and data.stats) and the one
# evaluation they all use (E: ours-gt on validation seeds 100000-100019, 128 px, one worker; append
# --method, --mismatch-prob and --out).
set -e
cd "$(git rev-parse --show-toplevel 2>/dev/null || echo /work/main)"
T=.venv/bin/topovla
E="$T evaluate --task box_pickup --trials 20 --split val --image-size 128 --set gt_prompts.num_candidates=4 --workers 1 --videos 0"
FT="$T train-vla --config configs/vla/cpu.yaml --overwrite --set train.steps=500 --set train.lr=3.0e-4 \
    --set train.warmup_steps=50 --set data.nominal_share=0.5"
