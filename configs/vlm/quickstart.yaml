# Native VLM (h^v classification + waypoints), quickstart size: minutes on a 2-core CPU.
#   topovla train-vlm --config configs/vlm/quickstart.yaml --data <dataset folders...> [--val <held-out>]
policy: native_vlm
model:
  image_size: 96
  encoder_channels: [32, 64, 128]
  stem_stride: 4
  dim: 128
  heads: 4
  depth: 3
  waypoint_depth: 2
  hv_values: [-1, 0, 1, 2]  # the integer h^v range the tasks admit
  max_waypoints: 16         # point slots (>= the dataset's longest prompt)
train:
  output_dir: runs/vlm_quickstart
  steps: 300
  batch_size: 32
  lr: 1.0e-3
  warmup_steps: 30          # cosine with 10% warm-up, as the paper's VLM schedule
  min_lr_ratio: 0.0
  precision: fp32
  num_threads: 1            # small models on a shared CPU: 1 thread was 5-10x faster than 2 (BENCHMARKS.md)
  log_every: 10
  save_every: 100
  eval_every: 100
data:
  dirs: []
  val_dirs: []              # held-out configurations for the eval hook (h^v accuracy, waypoint px)
  val_samples: 256
  sources: null
  success_only: true
  balance: null             # "hv": every h^v class equally often (the pipeline presets set it)
  real_labels: null         # {folder, labels, share: 0.05, instruction, h_star}: human-labelled real h^v images
