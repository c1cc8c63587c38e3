# Box Pickup at the standard CPU scale of the reported runs (issue 14): all methods, one pipeline seed in
# about 90 minutes on 2 cores. Reported results: pipeline seeds 0, 1, 2 on the test split, e.g.
#   topovla pipeline --config configs/pipeline/box_pickup.yaml --seed 1 --out ../topovla_runs/box_pickup/seed1
# (`seed` shifts the demonstrations, Algorithm 1 and training seeds, never the evaluation seeds; see
# topovla_ms/splits.py). 50 trials per method is the issue's floor (the paper's count is 100) so that the
# seven methods fit the budget.
out_dir: runs/box_pickup
task: box_pickup
seed: 0
jobs: 2
collect:                       # D_nominal
  preset: configs/collect/box_pickup.yaml
  episodes: 60
  image_size: [128, 128]
  domain_randomization: false
  env_kwargs: {mismatch_prob: 0.0}
train_base:
  # THE VLA RECIPE of every VLA training below (anchor &vla_recipe): change it here only.
  preset: &vla_recipe configs/vla/cpu.yaml   # issue 13's recipe (BENCHMARKS "VLA learning")
  train: &vla_train {steps: 1000}
augment:                       # Algorithm 1 with pi_base: D_corr and D_cont
  episodes: 40                 # 10 gave 5 corrections and ours-gt lifted 0 of 19 validation mismatched starts;
                               # 40 gave 26 and 9 of 19 (BENCHMARKS, "Results protocol")
  seed: 10000
  image_size: [128, 128]
  mismatch_prob: 0.5
  max_steps: 120
  perturb_every: 20
  max_corrections_per_episode: 2
  num_candidates: 4
  continue_to: end             # continuations go on with the oracle to the task's end: ours-gt lifted after a
                               # correction on 70/114 validation starts vs 45/114 with `subgoal`
                               # (results/vla_learning/box_cont_end/)
train_vlm:                     # the extended recipe: D_train + simulator-labelled configurations
  preset: configs/vlm/quickstart.yaml
  train: {steps: 1000}
  data: {balance: hv}
  hv_configurations: {configurations: 200, image_size: 128, oracle_steps: 20, random_steps: 10, share: 0.3}
eval_vlm:                      # Table II: the reset-state set + the held-out sets, per class
  split: test
  configurations: 100          # reset states (the paper's count)
  image_size: 128
  sets:
    oracle: {configurations: 50, image_size: 128}
    rollout: {configurations: 50, image_size: 128}
    dr: {configurations: 50, image_size: 128}
    near_post: {configurations: 50, image_size: 128}
train_vla:                     # ours' VLA: pi_base fine-tuned on D_train, half of every batch nominal,
  preset: *vla_recipe          # pi_base's statistics widened to D_train's spread: under pi_base's own the
  init: base                   # corrections are 10-2,000 sd targets and the VLA corrects 2-5x slower
  train: {steps: 500, lr: 3.0e-4, warmup_steps: 50}   # (results/vla_learning/box_finetune_stats/)
  data: {nominal_share: 0.5, stats: widened}
train_peek_vlm: &peek_vlm      # PEEK on D_nominal (method peek)
  preset: configs/vlm/quickstart.yaml
  policy: native_peek_vlm
  train: {steps: 1000}
train_peek_vla:
  preset: *vla_recipe
  train: *vla_train
train_peek_vlm_dtrain: *peek_vlm   # PEEK on D_train (method peek-train)
train_peek_vla_dtrain:
  preset: *vla_recipe
  train: *vla_train
evaluate:                      # same test seeds for every method and pipeline seed; half the starts mismatched
  split: test
  methods: [base, peek, peek-train, ours, ours-noprompt, ours-gt, oracle]
  trials: 50
  mismatch_prob: 0.5
  image_size: 128
  workers: 2
  videos: 2
  gt_prompts: {num_candidates: 4}
