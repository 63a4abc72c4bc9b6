# Q2 of the paper (Sec. 5.2, Fig. 2, App. F.2): latent spaces of size 2 trained on the
# APC- and OPC-curated datasets with the APC (action KL) and OPC (occupancy KL) losses.
envs: [reacher, mountain_car, hopper]
seed: 0
torch_threads: null         # e.g. 1 when running one process per score side by side
scores: [APC, OPC]           # curated datasets of sota-implementations/curation
losses: [action_kl, occupancy_kl]

collector:
  trajectories_per_policy: 20          # App. E
  downsample_per_env: {mountain_car: 10}   # temporal stride of the training states (CPU budget)

train:                       # Alg. 1, App. E
  latent_dim: 2
  batch_size: 5
  inner_steps: 5             # I (the paper does not give it)
  k: 30
  lr: 0.001                  # Adam (the paper does not give it)
  coverage: 0.99             # iterations: every policy drawn with probability >= 0.99
  iterations_per_env: {}     # e.g. +train.iterations_per_env.hopper=1000 caps the coverage rule
  log_interval: 20
  checkpoint_interval: 100

grid:                        # decoded latent grid over the box of the encoded dataset
  size: 21
  trajectories_per_cell: 5

logger:
  backend: csv               # or wandb (offline: WANDB_MODE=offline)

paths:
  curation_dir: runs/curation   # where curation.py wrote curated_{APC,OPC} per env
  work_dir: runs/compression    # trajectory stores, checkpoints, logs (resumable)
  results_dir: null             # tables and figures; null: results/ beside this script

hydra:
  run:
    dir: ${paths.work_dir}/hydra/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
