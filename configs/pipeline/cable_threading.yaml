# Cable Threading end to end (h^v_0 = 0 -> h* = 1), native models on a CPU; ~an hour on 2 cores.
#   topovla pipeline --config configs/pipeline/cable_threading.yaml
out_dir: runs/cable_threading
task: cable_threading
seed: 0
jobs: 2
collect:
  preset: configs/collect/cable_threading.yaml
  episodes: 30
  image_size: [128, 128]
train_base:
  preset: configs/vla/quickstart.yaml
  train: {steps: 1000}
augment:
  episodes: 10
  seed: 10000
  image_size: [128, 128]
  max_steps: 120
  perturb_every: 15
  max_corrections_per_episode: 3
train_vlm:
  preset: configs/vlm/quickstart.yaml
  train: {steps: 1000, lr: 1.0e-3}
  data: {balance: hv}
  hv_configurations: {configurations: 300, image_size: 128, oracle_steps: 40}  # h^v = 1 only once threaded (mid-episode)
eval_vlm:
  configurations: 100
  image_size: 128
  seed: 500000
  oracle_steps: 30             # start states all have h^v = 0; up to 30 oracle steps gives ~60% threaded
train_vla:
  preset: configs/vla/quickstart.yaml
  train: {steps: 1000}
train_peek_vlm:
  preset: configs/vlm/quickstart.yaml
  policy: native_peek_vlm
  train: {steps: 1000}
train_peek_vla:
  preset: configs/vla/quickstart.yaml
  train: {steps: 1000}
evaluate:
  methods: [base, peek, ours, oracle]
  trials: 100                  # the paper's count for Cable Threading
  seed: 100000
  image_size: 128
  workers: 2
  videos: 2
