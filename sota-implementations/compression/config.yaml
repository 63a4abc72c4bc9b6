# Q2 of the paper (Sec. 5.2, Fig. 2, App. F.2): latent spaces of size 2 (hopper also 3) on the
# APC- and OPC-curated datasets with the APC (action KL) and OPC (occupancy KL) losses,
# judged by rollouts of the reconstructed policies (the yardstick) and by latent grids.
envs: [reacher, mountain_car, hopper]
seed: 0                      # the data: Q1's curation and the trajectory collection
seeds: [888, 999]            # App. E: the ablation's latent spaces (initialization, batches)
torch_threads: null          # e.g. 1 when running one process per score side by side
stop_at: null                # e.g. "2026-12-24 16:50" (UTC): start no run that would end after it
scores: [APC, OPC]           # curated datasets of sota-implementations/curation
losses: [action_kl, occupancy_kl]

collector:
  trajectories_per_policy: 20          # App. E; every step is stored

latent_dims_per_env:         # 2: Fig. 2's maps; hopper also 3 (App. F's ablation, 3-D maps)
  reacher: [2]
  mountain_car: [2]
  hopper: [2, 3]

train:                       # Alg. 1, App. E
  batch_size: 5
  inner_steps: 5             # I (the paper does not give it)
  k: 30
  lr: 0.001                  # Adam (the paper does not give it)
  action_std: fixed          # OccupancyKLLoss likelihood: fixed | original | policy (paper-literal)
  bandwidth: 0.1             # its kernel std with action_std=fixed, in action units
  self_normalized: false     # true: eq. 1's self-normalized weights; false: mixture ratios / N
  length_normalized: true    # each trajectory's likelihood tempered to the batch's mean length
  particle_stride_per_env: {mountain_car: 10}   # particles (and the action loss's states): every s-th valid state (default 1)
  likelihood_stride_per_env: {mountain_car: 10, hopper: 4}   # occupancy loss: likelihoods from every s-th valid step, scaled (default 1; README: chosen by the yardstick)
  coverage: 0.99             # iterations: every policy drawn with probability >= 0.99
  iterations_per_env: {}     # e.g. +train.iterations_per_env.hopper=1000 caps the coverage rule
  log_interval: 20
  checkpoint_interval: 100
  yardstick_interval: null   # e.g. 500: log the rollout yardstick (50 policies) during training

yardstick:                   # rollouts of originals and reconstructions from the same states
  policies: 250              # a seeded subset of the curated dataset
  trajectories_per_policy: 5
  seed: 1

grid:                        # decoded latent grids over boxes of the encoded dataset
  size: 21                   # cells per latent coordinate at latent_dim 2
  size_3d: 11                # ... at latent_dim 3 (1,331 cells)
  trajectories_per_cell: 5
  quantiles: [0.01, 0.99]    # the quantile box; the min-max box is always evaluated too

logger:
  backend: csv               # or wandb (offline: WANDB_MODE=offline)

paths:
  curation_dir: runs/curation   # where curation.py wrote curated_{APC,OPC} per env
  work_dir: runs/compression    # trajectory stores, checkpoints, logs (resumable)
  results_dir: null             # tables, figures, records; null: work_dir/results, or with
                                # refresh_results the committed results/ beside this script

refresh_results: false          # true: write the committed results/ (this configuration only)

defaults:                    # Hydra makes no folder or file of its own (README, Development)
  - override hydra/job_logging: none   # it configures no logging: no <script>.log file
  - _self_

hydra:
  run:
    dir: .                   # no outputs/<date>/<time>/ folder per run
  output_subdir: null        # no .hydra/ copy of the config
  job:
    chdir: false             # relative paths are from the launch dir
