# Cable Threading (h^v_0 = 0 -> h* = 1) at the standard CPU scale of the reported runs (issue 14): all
# methods, one pipeline seed in about 90 minutes on 2 cores. Reported results: pipeline seeds 0, 1, 2 on
# the test split, e.g.
#   topovla pipeline --config configs/pipeline/cable_threading.yaml --seed 1 --out ../topovla_runs/cable_threading/seed1
# 50 trials per method is the issue's floor (the paper's count is 100) so that the seven methods fit.
out_dir: runs/cable_threading
task: cable_threading
seed: 0
jobs: 2
collect:
  preset: configs/collect/cable_threading.yaml
  episodes: 40
  image_size: [128, 128]
train_base:
  # THE VLA RECIPE of every VLA training below (anchor &vla_recipe): change it here only.
  preset: &vla_recipe configs/vla/cpu.yaml   # issue 13's recipe (BENCHMARKS "VLA learning")
  train: &vla_train {steps: 2000}
augment:
  episodes: 10
  seed: 10000
  image_size: [128, 128]
  max_steps: 120
  perturb_every: 15
  max_corrections_per_episode: 3
  # Cable's recipe (issue 13, validation split, results/vla_learning/cable_hold_rotation/): corrections keep
  # the TCP orientation, and D_train = D_nominal + D_corr, without D_cont. Every Cable continuation is the
  # IK fallback, whose left-arm approach to the regrasp is 1.5-4 nominal std off the oracle's; ours-gt:
  # planned + continuations 6/40, hold + continuations 10/40, hold without them 19/40 (pi_base 16/40).
  # Box Pickup keeps both defaults (there, dropping D_cont lifts on 0/19). Continuations are still
  # generated and stored (Algorithm 1 is unchanged); the training sections below leave them out.
  correction_rotation: hold
train_vlm:
  preset: configs/vlm/quickstart.yaml
  train: {steps: 1000, lr: 1.0e-3}
  data: {balance: hv, sources: &dtrain [nominal, correction]}
  hv_configurations: {configurations: 300, image_size: 128, oracle_steps: 40}  # h^v = 1 only once threaded (mid-episode)
eval_vlm:
  split: test
  configurations: 100
  image_size: 128
  oracle_steps: 30             # start states all have h^v = 0; up to 30 oracle steps gives ~60% threaded
  sets:
    oracle: {configurations: 50, image_size: 128}
    rollout: {configurations: 50, image_size: 128}
    dr: {configurations: 50, image_size: 128}
train_vla:                     # ours' VLA: pi_base fine-tuned on D_train, half of every batch nominal
  preset: *vla_recipe
  init: base
  train: {steps: 500, lr: 3.0e-4, warmup_steps: 50}
  data: {nominal_share: 0.5, sources: *dtrain}
train_peek_vlm: &peek_vlm
  preset: configs/vlm/quickstart.yaml
  policy: native_peek_vlm
  train: {steps: 1000}
train_peek_vla:
  preset: *vla_recipe
  train: *vla_train
train_peek_vlm_dtrain:         # PEEK on the same D_train as ours
  preset: configs/vlm/quickstart.yaml
  policy: native_peek_vlm
  train: {steps: 1000}
  data: {sources: *dtrain}
train_peek_vla_dtrain:
  preset: *vla_recipe
  train: *vla_train
  data: {sources: *dtrain}
evaluate:
  split: test
  methods: [base, peek, peek-train, ours, ours-noprompt, ours-gt, oracle]
  trials: 50
  image_size: 128
  workers: 2
  videos: 2
  gt_prompts: {num_candidates: 4, correction_rotation: hold}
