out_dir: runs/box_pickup
task: box_pickup
seed: 2
jobs: 2
collect:
  task: box_pickup
  episodes: 60
  out: runs/data/box_pickup_nominal
  seed: 0
  image_size:
  - 128
  - 128
  domain_randomization: false
  env_kwargs:
    mismatch_prob: 0.0
train_base:
  policy: native_vla
  model:
    image_size: 96
    state_dim: 32
    action_dim: 14
    chunk_size: 10
    objective: flow
    encoder_channels:
    - 32
    - 64
    - 128
    stem_stride: 4
    dim: 128
    heads: 4
    context_depth: 2
    expert_depth: 3
    num_inference_steps: 10
    image_shift: 4
  train:
    output_dir: runs/vla_cpu
    steps: 1000
    batch_size: 32
    lr: 0.001
    warmup_steps: 100
    min_lr_ratio: 0.05
    weight_decay: 0.01
    grad_clip: 1.0
    ema_decay: 0.998
    precision: fp32
    num_threads: 1
    log_every: 20
    save_every: 500
    keep_last: 0
  data:
    dirs: []
    lerobot: []
    lerobot_share: null
    sources: null
    success_only: true
    draw_prompts: true
    stats_batches: 16
    nominal_share: null
augment:
  episodes: 40
  seed: 10000
  image_size:
  - 128
  - 128
  mismatch_prob: 0.5
  max_steps: 120
  perturb_every: 20
  max_corrections_per_episode: 2
  num_candidates: 4
  continue_to: end
train_vlm:
  policy: native_vlm
  model:
    image_size: 96
    encoder_channels:
    - 32
    - 64
    - 128
    stem_stride: 4
    dim: 128
    heads: 4
    depth: 3
    waypoint_depth: 2
    hv_values:
    - -1
    - 0
    - 1
    - 2
    max_waypoints: 16
  train:
    output_dir: runs/vlm_quickstart
    steps: 1000
    batch_size: 32
    lr: 0.001
    warmup_steps: 30
    min_lr_ratio: 0.0
    precision: fp32
    num_threads: 1
    log_every: 10
    save_every: 100
    eval_every: 100
  data:
    dirs: []
    val_dirs: []
    val_samples: 256
    sources: null
    success_only: true
    balance: hv
    real_labels: null
  hv_configurations:
    configurations: 200
    image_size: 128
    oracle_steps: 20
    random_steps: 10
    share: 0.3
eval_vlm:
  split: test
  configurations: 100
  image_size: 128
  sets:
    oracle:
      configurations: 50
      image_size: 128
    rollout:
      configurations: 50
      image_size: 128
    dr:
      configurations: 50
      image_size: 128
    near_post:
      configurations: 50
      image_size: 128
train_vla:
  policy: native_vla
  model:
    image_size: 96
    state_dim: 32
    action_dim: 14
    chunk_size: 10
    objective: flow
    encoder_channels:
    - 32
    - 64
    - 128
    stem_stride: 4
    dim: 128
    heads: 4
    context_depth: 2
    expert_depth: 3
    num_inference_steps: 10
    image_shift: 4
  train:
    output_dir: runs/vla_cpu
    steps: 500
    batch_size: 32
    lr: 0.0003
    warmup_steps: 50
    min_lr_ratio: 0.05
    weight_decay: 0.01
    grad_clip: 1.0
    ema_decay: 0.998
    precision: fp32
    num_threads: 1
    log_every: 20
    save_every: 500
    keep_last: 0
  data:
    dirs: []
    lerobot: []
    lerobot_share: null
    sources: null
    success_only: true
    draw_prompts: true
    stats_batches: 16
    nominal_share: 0.5
    stats: widened
  init: base
train_peek_vlm:
  policy: native_peek_vlm
  model:
    image_size: 96
    encoder_channels:
    - 32
    - 64
    - 128
    stem_stride: 4
    dim: 128
    heads: 4
    depth: 3
    waypoint_depth: 2
    hv_values:
    - -1
    - 0
    - 1
    - 2
    max_waypoints: 16
  train:
    output_dir: runs/vlm_quickstart
    steps: 1000
    batch_size: 32
    lr: 0.001
    warmup_steps: 30
    min_lr_ratio: 0.0
    precision: fp32
    num_threads: 1
    log_every: 10
    save_every: 100
    eval_every: 100
  data:
    dirs: []
    val_dirs: []
    val_samples: 256
    sources: null
    success_only: true
    balance: null
    real_labels: null
train_peek_vla:
  policy: native_vla
  model:
    image_size: 96
    state_dim: 32
    action_dim: 14
    chunk_size: 10
    objective: flow
    encoder_channels:
    - 32
    - 64
    - 128
    stem_stride: 4
    dim: 128
    heads: 4
    context_depth: 2
    expert_depth: 3
    num_inference_steps: 10
    image_shift: 4
  train:
    output_dir: runs/vla_cpu
    steps: 1000
    batch_size: 32
    lr: 0.001
    warmup_steps: 100
    min_lr_ratio: 0.05
    weight_decay: 0.01
    grad_clip: 1.0
    ema_decay: 0.998
    precision: fp32
    num_threads: 1
    log_every: 20
    save_every: 500
    keep_last: 0
  data:
    dirs: []
    lerobot: []
    lerobot_share: null
    sources: null
    success_only: true
    draw_prompts: true
    stats_batches: 16
    nominal_share: null
train_peek_vlm_dtrain:
  policy: native_peek_vlm
  model:
    image_size: 96
    encoder_channels:
    - 32
    - 64
    - 128
    stem_stride: 4
    dim: 128
    heads: 4
    depth: 3
    waypoint_depth: 2
    hv_values:
    - -1
    - 0
    - 1
    - 2
    max_waypoints: 16
  train:
    output_dir: runs/vlm_quickstart
    steps: 1000
    batch_size: 32
    lr: 0.001
    warmup_steps: 30
    min_lr_ratio: 0.0
    precision: fp32
    num_threads: 1
    log_every: 10
    save_every: 100
    eval_every: 100
  data:
    dirs: []
    val_dirs: []
    val_samples: 256
    sources: null
    success_only: true
    balance: null
    real_labels: null
train_peek_vla_dtrain:
  policy: native_vla
  model:
    image_size: 96
    state_dim: 32
    action_dim: 14
    chunk_size: 10
    objective: flow
    encoder_channels:
    - 32
    - 64
    - 128
    stem_stride: 4
    dim: 128
    heads: 4
    context_depth: 2
    expert_depth: 3
    num_inference_steps: 10
    image_shift: 4
  train:
    output_dir: runs/vla_cpu
    steps: 1000
    batch_size: 32
    lr: 0.001
    warmup_steps: 100
    min_lr_ratio: 0.05
    weight_decay: 0.01
    grad_clip: 1.0
    ema_decay: 0.998
    precision: fp32
    num_threads: 1
    log_every: 20
    save_every: 500
    keep_last: 0
  data:
    dirs: []
    lerobot: []
    lerobot_share: null
    sources: null
    success_only: true
    draw_prompts: true
    stats_batches: 16
    nominal_share: null
evaluate:
  split: test
  methods:
  - base
  - peek
  - peek-train
  - ours
  - ours-noprompt
  - ours-gt
  - oracle
  trials: 50
  mismatch_prob: 0.5
  image_size: 128
  workers: 2
  videos: 2
  gt_prompts:
    num_candidates: 4
