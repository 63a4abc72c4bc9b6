# Q3 of the paper (Sec. 5.3, Fig. 3, App. F.3) at the budget of a 2-core CPU: PGPE in the
# OPC and APC latent spaces (latent_dim = 2, the autoencoders of sota-implementations/compression),
# with and without warm start, PGPE in the parameter space, and SAC / TD3 / DDPG.
env: mountain_car
seeds: [0, 1, 2]
methods: [WS-O-PGPE, O-PGPE, A-PGPE, P-PGPE, sac, td3, ddpg]
latent_dim: 2
report_only: false           # true: figure and table of the finished runs only

latents:                     # method -> (curated dataset, compression loss, seed) of the Q2 runs
  O: {dataset: OPC, loss: occupancy_kl, seed: 888}
  A: {dataset: APC, loss: action_kl, seed: 888}

tasks_per_env:               # the task(s) each env is optimized on (one each fits the budget)
  mountain_car: [standard]
  reacher: [speed]
  hopper: [forward]

pgpe:                        # App. E: learning rates per env; popsize 8
  generations_per_env: {mountain_car: 30, reacher: 100, hopper: 100}   # 8 episodes each
  popsize: 8
  lr_decay: 1.0
  per_env:
    mountain_car: {stdev_init: 1.0, center_lr: 0.11, stdev_lr: 0.1}   # standard / left
    reacher: {stdev_init: 1.0, center_lr: 0.1, stdev_lr: 0.05}
    hopper: {stdev_init: 1.0, center_lr: 0.11, stdev_lr: 0.1}         # stdev lr not given
warm_start:                  # App. E: 40 codes (latent_dim = 3; used for 2 too)
  codes: 40
  per_env:
    mountain_car: {stdev_init: 0.1, center_lr: 0.01, stdev_lr: 0.05}
    reacher: {stdev_init: 0.1, center_lr: 0.1, stdev_lr: 0.05}        # initial stdev not given
    hopper: {stdev_init: 0.1, center_lr: 0.1, stdev_lr: 0.05}         # reacher's, as App. E says

baselines:                   # App. E (APC's mountain_car / reacher settings) where given
  total_frames: 10000        # env steps of each baseline run (CPU budget)
  frames_per_batch: 32
  optim_steps_per_batch: 8   # App. E: 32 (update-to-data 1); 8 to fit the CPU budget
  init_random_frames: 1000
  batch_size: 256
  eval_interval: 10          # collections (320 env steps) between evaluations
  exploration_std_per_env: {mountain_car: 0.75, reacher: 0.5, hopper: 0.1}   # TD3 / DDPG

torch_threads: null          # e.g. 1 on a shared machine; null: torch's default

paths:
  curation_dir: runs/curation
  compression_dir: runs/compression
  work_dir: runs/optimization
  results_dir: null

defaults:                    # Hydra makes no folder or file of its own (README, Development)
  - override hydra/job_logging: none   # it configures no logging: no <script>.log file
  - _self_

hydra:
  run:
    dir: .                   # no outputs/<date>/<time>/ folder per run
  output_subdir: null        # no .hydra/ copy of the config
  job:
    chdir: false             # relative paths are from the launch dir
