# Q3 of the paper (Sec. 5.3, Fig. 3, App. F.3): solve every task by searching latent spaces.
# One run = one record under results/records/<env>/ (JSON: settings, learning curve, wall time);
# finished records are skipped, and every table and figure is rebuilt from the records alone.
env: hopper
part: [latent, parameter, baseline]   # which kinds of runs to do (report: none, see report_only);
                                      # kept: the "kept" records of latent spaces trained before them
report_only: false                    # true: rebuild the tables and figures from the records

latent:                      # latent spaces (App. E: 10 seeds per latent dim) and their searches
  seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  dims_per_env:              # the paper's latent dims; the first is run first at every seed
    mountain_car: [3, 2, 1]
    reacher: [3, 5, 8]
    hopper: [3, 5, 8]
  families:                  # method family -> curated dataset (Q1) and compression loss (Q2)
    O: {dataset: OPC, loss: occupancy_kl}
    A: {dataset: APC, loss: action_kl}
  data_seed: 0               # the trajectory collection of each curated dataset (as Q2)
  trajectories_per_policy: 20
  train:                     # Alg. 1, as the Q2 default (sota-implementations/compression)
    batch_size: 5
    inner_steps: 5
    k: 30
    lr: 0.001
    action_std: fixed
    bandwidth: 0.1
    self_normalized: false
    length_normalized: true
    particle_stride_per_env: {mountain_car: 10}
    likelihood_stride_per_env: {mountain_car: 10, hopper: 4}
    iterations_per_env: {}   # null: the coverage rule (0.99); e.g. {hopper: 50} for a trial run
  yardstick: {policies: 250, trajectories_per_policy: 5, seed: 1}

tasks: null                  # null: every task of the env; e.g. [standard] for a trial run
first_tasks_per_env: {hopper: [backward]}   # run first: the paper's headline Q3 claim
budget_per_env: {mountain_car: 100000, reacher: 50000, hopper: 100000}  # env steps, every method
evaluation:                  # every method's curve: its greedy solution on the same episodes
  episodes: 10
  seed: 0
  points: 20                 # evaluations per budget (every budget / points env steps)

pgpe:                        # App. E: popsize 8, Adam beta1 = 0.1, exponential lr decay
  seed: 0                    # App. E: one PGPE seed per latent space
  popsize: 8
  lr_decay: 0.99             # per generation (App. E gives no rate)
  per_task:                  # {stdev_init, center_lr, stdev_lr}; App. E where it says
    mountain_car:
      standard: {stdev_init: 1.0, center_lr: 0.11, stdev_lr: 0.1}
      left: {stdev_init: 1.0, center_lr: 0.11, stdev_lr: 0.1}
      speed: {stdev_init: 1.0, center_lr: 0.02, stdev_lr: 0.01}     # initial sigma not given
      height: {stdev_init: 0.1, center_lr: 0.01, stdev_lr: 0.01}    # stdev lr not given
    reacher:
      speed: {stdev_init: 1.0, center_lr: 0.1, stdev_lr: 0.05}      # initial sigma not given
      clockwise: {stdev_init: 1.0, center_lr: 0.1, stdev_lr: 0.05}
      c-clockwise: {stdev_init: 1.0, center_lr: 0.1, stdev_lr: 0.05}
      radial: {stdev_init: 1.0, center_lr: 0.1, stdev_lr: 0.05}
    hopper:                                                         # stdev lr, sigma not given
      forward: {stdev_init: 1.0, center_lr: 0.11, stdev_lr: 0.1}
      backward: {stdev_init: 1.0, center_lr: 0.11, stdev_lr: 0.1}
      standstill: {stdev_init: 1.0, center_lr: 0.11, stdev_lr: 0.1}
      standard: {stdev_init: 1.0, center_lr: 0.11, stdev_lr: 0.1}
  warm_start_per_env:        # WS-O-PGPE after the warm start (App. E)
    mountain_car: {stdev_init: 0.1, center_lr: 0.01, stdev_lr: 0.05}
    reacher: {stdev_init: 0.1, center_lr: 0.1, stdev_lr: 0.05}      # not given: hopper's
    hopper: {stdev_init: 0.1, center_lr: 0.1, stdev_lr: 0.05}       # initial sigma not given
  warm_start_codes: {base: 16, per_dim: 8}   # 16 + 8 d codes: App. E's 40 / 56 / 80 for d = 3 / 5 / 8
  parameter_seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]     # P-PGPE: PGPE in the raw parameter space

baselines:                   # SAC / TD3 / DDPG with an actor of the compressed policies' shape
  algorithms: [td3, ddpg, sac]
  seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]   # trained at once (README: what seeds share)
  frames_per_batch: 32       # App. E: train frequency 32, 32 gradient steps (update-to-data 1)
  optim_steps_per_batch: 32
  init_random_frames_per_env: {mountain_car: 1000, reacher: 1000, hopper: 10000}  # Zoo: hopper
  batch_size: 256
  critic_cells: 64           # README: what 256 would cost
  exploration_std_per_env: {mountain_car: 0.75, reacher: 0.5, hopper: 0.1}   # TD3 / DDPG
  sac_gsde_per_env: {mountain_car: true, reacher: true, hopper: false}   # App. E; Zoo Hopper: none

torch_threads: 1             # one per process: run one process per core side by side
stop_at: null                # e.g. "2026-12-20 00:10" (UTC): start no run that would end after
                             # it, by the longest finished one like it (README: sessions)

paths:
  curation_dir: runs/curation       # Q1's curated datasets and their trajectories
  work_dir: runs/q3                 # trajectory stores, checkpoints (resumable; not committed)
  results_dir: null                 # null: work_dir/results, or with refresh_results the
                                    # committed results/ beside this script (records too)

refresh_results: false              # true: write the committed results/ (this configuration only)

defaults:                    # Hydra makes no folder or file of its own (README, Development)
  - override hydra/job_logging: none
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
