# The CPU recipe (issue #13): the native VLA that learns the tasks from scratch on 2 cores in <= 30 minutes.
# Same architecture as the quickstart preset, plus what small from-scratch visuomotor policies need
# (diffusion_policy / DrQ): random-shift image augmentation, EMA weights, and enough optimizer steps.
# Ablations and the learning curves behind every value: BENCHMARKS.md, "VLA learning".
#   topovla train-vla --config configs/vla/cpu.yaml --data <dataset folders...>
policy: native_vla
model:
  image_size: 96            # input side (pixels); images are resized by the processor
  state_dim: 32
  action_dim: 14
  chunk_size: 10            # H_a
  objective: flow           # flow (pi0 flow matching) | regression
  encoder_channels: [32, 64, 128]
  stem_stride: 4            # 96 / (4 * 2^2) = 6 x 6 image tokens
  dim: 128
  heads: 4
  context_depth: 2
  expert_depth: 3
  num_inference_steps: 10   # Euler steps at inference
  image_shift: 4            # training-time random shift, pixels per axis at the 96 px input (DrQ)
train:
  output_dir: runs/vla_cpu
  steps: 1000              # Box Pickup: 90 % of nominal starts at 1,000 steps, 84-88 % at 2,000 (BENCHMARKS)
  batch_size: 32
  lr: 1.0e-3
  warmup_steps: 100
  min_lr_ratio: 0.05
  weight_decay: 0.01
  grad_clip: 1.0
  ema_decay: 0.998          # checkpoints hold the EMA weights
  precision: fp32
  num_threads: 1
  log_every: 20
  save_every: 500
  keep_last: 0              # keep every checkpoint: the learning curve evaluates them
data:
  dirs: []
  lerobot: []
  lerobot_share: null
  sources: null
  success_only: true
  draw_prompts: true
  stats_batches: 16
  nominal_share: null       # D_train: share of nominal frames per batch (the pipeline sets it for ours' VLA)
