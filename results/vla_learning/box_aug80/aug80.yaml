episodes: 40
image_size:
- 128
- 128
max_corrections_per_episode: 2
max_steps: 120
mismatch_prob: 0.5
num_candidates: 4
perturb_every: 20
policy: /work/exp/box_fresh/seed2/train_base
seed: 12000
task: box_pickup
