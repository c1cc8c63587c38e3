# Sourced by the Box Pickup validation experiment scripts here (issue 13): the repo root as working
# directory, the CLI, and the one evaluation they all use: ours-gt on validation seeds 100000-100019,
# 128 px, one worker (append --method, --mismatch-prob and --out).
set -e
cd "$(git rev-parse --show-toplevel 2>/dev/null || echo /work/main)"
T=.venv/bin/topovla
E="$T evaluate --task box_pickup --trials 20 --split val --image-size 128 --set gt_prompts.num_candidates=4 --workers 1 --videos 0"
