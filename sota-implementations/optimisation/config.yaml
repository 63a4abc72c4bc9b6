# Q3 of the paper (Sec. 5.3, Fig. 3, App. F.3) at the budget of a 2-core CPU: PGPE in the
# OPC and APC latent spaces (k = 2, the autoencoders of sota-implementations/compression),
# with and without warm start, PGPE in the parameter space, and SAC / TD3 / DDPG.
env: mountain_car
tasks: [standard]
seeds: [0, 1, 2]
methods: [WS-O-PGPE, O-PGPE, A-PGPE, P-PGPE, sac, td3, ddpg]
latent_dim: 2

latents:                     # method -> (curated dataset, compression loss) of the Q2 runs
  O: {dataset: OPC, loss: occupancy_kl}
  A: {dataset: APC, loss: action_kl}

pgpe:                        # App. E, mountain_car standard
  generations: 30
  popsize: 8
  stdev_init: 1.0
  center_lr: 0.11
  stdev_lr: 0.1
  lr_decay: 1.0
warm_start:                  # App. E, warm start on mountain_car
  codes: 40
  stdev_init: 0.1
  center_lr: 0.01
  stdev_lr: 0.05

baselines:                   # App. E (APC's mountain_car settings) where given
  total_frames: 20000
  frames_per_batch: 32
  optim_steps_per_batch: 8   # App. E: 32 (update-to-data 1); 8 to fit the CPU budget
  init_random_frames: 1000
  batch_size: 256
  eval_interval: 10          # collections (320 env steps) between evaluations
  exploration_std: {ddpg: 0.75, td3: 0.75}

paths:
  curation_dir: runs/curation
  compression_dir: runs/compression
  work_dir: runs/optimisation
  results_dir: null

hydra:
  run:
    dir: ${paths.work_dir}/hydra/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
