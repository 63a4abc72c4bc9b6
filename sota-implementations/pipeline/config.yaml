# The three stages of OPC for one env and task, from one config (Sec. 4). The defaults
# are the quickstart: mountain_car at a small scale (its time: benchmarks/README.md).
env: mountain_car
task: standard
seed: 0

curation:                    # stage 1 (paper: 50,000 policies, top 5 %)
  num_policies: 5000
  fraction: 0.05
  score: OPC                 # or APC
  stride: 10                 # temporal stride of the states the OPC score fits

compression:                 # stage 2, Alg. 1 (paper: 20 trajectories, P = 5, k = 30)
  loss: occupancy_kl         # or action_kl
  latent_dim: 2
  trajectories_per_policy: 5
  batch_size: 5
  inner_steps: 5
  k: 30
  action_std: fixed          # the loss's likelihood: one kernel std (see OccupancyKLLoss)
  bandwidth: 0.1             # that std, in action units
  self_normalized: false     # importance weights: mixture ratios / N (true: eq. 1 literal)
  length_normalized: true    # each trajectory's likelihood tempered to the mean length
  particle_stride: 10        # every 10th state is a particle; likelihoods use every step
  lr: 0.001
  iterations: null           # null: every policy drawn with probability >= 0.99
  yardstick_interval: null   # e.g. 100: log the rollout yardstick every 100 iterations

optimization:                # stage 3: warm start + PGPE (App. E, mountain_car warm start)
  warm_start_codes: 40
  generations: 25
  popsize: 8
  stdev_init: 0.1
  center_lr: 0.01
  stdev_lr: 0.05
  lr_decay: 1.0

logger:
  backend: csv               # or wandb (offline: WANDB_MODE=offline)

paths:
  work_dir: runs/pipeline/${env}   # every stage resumes from here
  results_dir: null                # the plots; null: work_dir/results, or with
                                   # refresh_results the committed results/ beside this script

refresh_results: false             # true: write the committed results/ (this configuration only)

defaults:                    # Hydra makes no folder or file of its own (README, Development)
  - override hydra/job_logging: none   # it configures no logging: no <script>.log file
  - _self_

hydra:
  run:
    dir: .                   # no outputs/<date>/<time>/ folder per run
  output_subdir: null        # no .hydra/ copy of the config
  job:
    chdir: false             # relative paths are from the launch dir
