# Rope Pulling (h^v = h* = 0 throughout: checks the pipeline does not hurt nominal skill) at the standard
# CPU scale of the reported runs (issue 14): all methods, one pipeline seed in about 90 minutes on 2 cores.
# Reported results: pipeline seeds 0, 1, 2 on the test split, e.g.
#   topovla pipeline --config configs/pipeline/rope_pulling.yaml --seed 1 --out ../topovla_runs/rope_pulling/seed1
out_dir: runs/rope_pulling
task: rope_pulling
seed: 0
jobs: 2
collect:
  preset: configs/collect/rope_pulling.yaml
  episodes: 40                 # 40 demonstrations, 3,000 steps: the best measured Rope pi_base (issue 13)
  image_size: [128, 128]
train_base:
  # THE VLA RECIPE of every VLA training below (anchor &vla_recipe): change it here only.
  preset: &vla_recipe configs/vla/cpu.yaml   # issue 13's recipe (BENCHMARKS "VLA learning")
  train: &vla_train {steps: 3000}   # results/vla_learning/rope_cpu40: 4/50 on val
augment:                       # perturbations never change h^v here, so D_corr / D_cont stay empty
  episodes: 4
  seed: 10000
  image_size: [128, 128]
  max_steps: 100
  perturb_every: 25
train_vlm:
  preset: configs/vlm/quickstart.yaml
  train: {steps: 500}
eval_vlm:                      # every configuration has h^v = 0 here: Table II's Rope row is one class
  split: test
  configurations: 100
  image_size: 128
  sets:
    oracle: {configurations: 50, image_size: 128}
    dr: {configurations: 50, image_size: 128}
train_vla:                     # ours' VLA: pi_base fine-tuned on D_train, half of every batch nominal
  preset: *vla_recipe
  init: base
  train: {steps: 500, lr: 3.0e-4, warmup_steps: 50}
  data: {nominal_share: 0.5}
train_peek_vlm: &peek_vlm
  preset: configs/vlm/quickstart.yaml
  policy: native_peek_vlm
  train: {steps: 1000}
train_peek_vla:
  preset: *vla_recipe
  train: *vla_train
train_peek_vlm_dtrain: *peek_vlm
train_peek_vla_dtrain:
  preset: *vla_recipe
  train: *vla_train
evaluate:
  split: test
  methods: [base, peek, peek-train, ours, ours-noprompt, ours-gt, oracle]
  trials: 50                   # the paper's count for Rope Pulling
  image_size: 128
  workers: 2
  videos: 2
  gt_prompts: {num_candidates: 4}
