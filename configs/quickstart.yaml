# The embedded default: the whole pipeline on Box Pickup with the native models, on a 2-core CPU.
#   topovla pipeline --config configs/quickstart.yaml        (what `make quickstart` runs)
# Each stage names a preset and overrides it; the resolved sections are what the stage cache hashes, so
# editing a preset re-runs that stage and everything after it.
out_dir: runs/quickstart
task: box_pickup
seed: 0
jobs: 2                        # independent stages (the VLM and VLA trainings) run side by side, a core each

collect:                       # D_nominal: oracle demonstrations from nominal starts (h^v_0 = h* = 0)
  preset: configs/collect/quickstart.yaml
  episodes: 24                 # pi_base: 72 % of nominal starts from 24 demos, 58 % from 12 (BENCHMARKS)
  image_size: [128, 128]
  domain_randomization: false
  env_kwargs: {mismatch_prob: 0.0}

train_base:                    # pi_base: the VLA trained on D_nominal only
  # THE VLA RECIPE of every VLA training below (anchor &vla_recipe), as in configs/pipeline/*.yaml
  preset: &vla_recipe configs/vla/cpu.yaml
  train: &vla_train {steps: 1000}

augment:                       # Algorithm 1 with pi_base: D_corr and D_cont
  episodes: 4
  seed: 10000
  image_size: [128, 128]
  mismatch_prob: 0.5           # half the instances start with h^v_0 = 1, the rest rely on perturbations
  max_steps: 80                # of each pi_base rollout
  perturb_every: 20
  max_corrections_per_episode: 2
  num_candidates: 4
  continue_to: end             # as the Box preset: continuations go on with the oracle to the task's end

train_vlm:                     # f_hv and f_way on D_nominal + D_corr + D_cont
  preset: configs/vlm/quickstart.yaml
  train: {steps: 300}
  data: {balance: hv}          # every h^v class equally often (the h^v = 1 frames are ~20 % of D_train)
  hv_configurations:           # + h^v-only rows from random simulator-labelled configurations (seeds 300000+)
    configurations: 150
    image_size: 128
    oracle_steps: 20           # k ~ U{0..20} noisy oracle steps, then r ~ U{0..10} random ones: varied arm poses
    random_steps: 10
    share: 0.3

eval_vlm:                      # Table II: f_hv accuracy on unseen simulator-labelled configurations
  configurations: 40
  image_size: 128
  seed: 500000

train_vla:                     # ours' VLA: pi_base fine-tuned on D_train with prompts drawn, half of every batch nominal,
  preset: *vla_recipe          # pi_base's statistics widened to D_train's spread (as the Box preset: under pi_base's
  init: base                   # own the corrections are 10-2,000 sd targets; results/vla_learning/box_finetune_stats/)
  train: {steps: 300, lr: 3.0e-4, warmup_steps: 30}
  data: {nominal_share: 0.5, stats: widened}

train_peek_vlm:                # PEEK's VLM (paths + masking points) on D_nominal
  preset: configs/vlm/quickstart.yaml
  policy: native_peek_vlm
  train: {steps: 300}

train_peek_vla:                # PEEK's VLA on D_nominal in PEEK's masked, path-drawn representation
  preset: *vla_recipe
  train: *vla_train

evaluate:                      # same seeds for every method; half the starts mismatched (h^v_0 = 1)
  methods: [base, peek, ours]
  trials: 10
  seed: 100000
  mismatch_prob: 0.5
  image_size: 128
  workers: 2
  videos: 2
