# The smallest end-to-end run: every stage on Box Pickup in a few minutes (used by tests/test_pipeline.py).
#   topovla pipeline --config configs/tiny.yaml --out /tmp/topovla_tiny
# Numbers from this preset mean nothing; it checks that the stages fit together.
out_dir: runs/tiny
task: box_pickup
seed: 0
jobs: 1
collect:
  preset: configs/collect/quickstart.yaml
  episodes: 1
  image_size: [48, 48]
  env_kwargs: {mismatch_prob: 0.0}
train_base:
  preset: configs/vla/quickstart.yaml
  model: {image_size: 48, stem_stride: 4, encoder_channels: [16, 32, 32], dim: 32, heads: 2, context_depth: 1, expert_depth: 1, image_shift: 2}
  train: {steps: 4, batch_size: 8, warmup_steps: 1, save_every: 0, plot: false, ema_decay: 0.9}
  data: {stats_batches: 2}
augment:
  episodes: 1
  seed: 10000
  image_size: [48, 48]
  mismatch_prob: 1.0          # start mismatched: the first perturbation needs a correction
  max_steps: 12
  perturb_every: 10
  perturb_std: 0.0           # keep the mismatched start as it is: Algorithm 1 must correct it
  max_corrections_per_episode: 1
  num_candidates: 2
  continue_steps: 20
train_vlm:
  preset: configs/vlm/quickstart.yaml
  model: {image_size: 48, stem_stride: 4, encoder_channels: [16, 32, 32], dim: 32, heads: 2, depth: 1, waypoint_depth: 1}
  train: {steps: 4, batch_size: 8, warmup_steps: 1, save_every: 0, eval_every: 0, plot: false}
  data: {balance: hv}
  hv_configurations: {configurations: 2, image_size: 48, share: 0.25}
train_vla:
  preset: configs/vla/quickstart.yaml
  init: base                  # fine-tune pi_base on D_train (the architecture and statistics are pi_base's)
  model: {image_shift: 2}     # training-time options are this section's (pi_base's shift)
  train: {steps: 4, batch_size: 8, warmup_steps: 1, save_every: 0, plot: false, ema_decay: 0.9}
  data: {stats_batches: 2, nominal_share: 0.5}
train_peek_vlm:
  preset: configs/vlm/quickstart.yaml
  policy: native_peek_vlm
  model: {image_size: 48, stem_stride: 4, encoder_channels: [16, 32, 32], dim: 32, heads: 2, depth: 1}
  train: {steps: 4, batch_size: 8, warmup_steps: 1, save_every: 0, eval_every: 0, plot: false}
train_peek_vla:
  preset: configs/vla/quickstart.yaml
  model: {image_size: 48, stem_stride: 4, encoder_channels: [16, 32, 32], dim: 32, heads: 2, context_depth: 1, expert_depth: 1}
  train: {steps: 4, batch_size: 8, warmup_steps: 1, save_every: 0, plot: false}
  data: {stats_batches: 2}
evaluate:
  methods: [base, peek, ours]
  trials: 1
  seed: 100000
  mismatch_prob: 1.0
  image_size: 48
  max_steps: 20
  workers: 1
  videos: 1
