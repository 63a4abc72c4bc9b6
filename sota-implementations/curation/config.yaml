# Q1 of the paper (Sec. 5.1, Fig. 1, App. F.1): curate the top 5 % of a random
# population by the APC novelty score and by the OPC uniqueness score.
envs: [mountain_car, reacher, hopper]
seed: 0                      # App. E: seed 0 for generation, collection and scoring

population:
  num_policies: 50000        # per env; override per env below if it does not fit
  num_policies_per_env: {}   # e.g. {hopper: 10000}

curation:
  fraction: 0.05

opc:                         # occupancy_uniqueness (eq. 5, App. B)
  num_components: 3
  covariance_type: full
  backend: torch
  reference: 256             # size of the reference subset of d_Psi (App. B.3)
  num_particles: 128
  stride_per_env: {mountain_car: 10, reacher: 1, hopper: 2}   # temporal downsampling

apc:                         # action_novelty (eq. 2)
  num_states: 100
  k: 15                      # k_n nearest policies

overwrite: false             # true: replace curated datasets of other settings in work_dir
torch_threads: null           # e.g. 1 on a shared machine; null: torch's default

paths:
  work_dir: runs/curation    # trajectory stores and scores (large, resumable), from the launch dir
  results_dir: null          # tables and figures; null: work_dir/results, or with
                             # refresh_results the committed results/ beside this script

refresh_results: false       # true: write the committed results/ (this configuration only)

defaults:                    # Hydra makes no folder or file of its own (README, Development)
  - override hydra/job_logging: none   # it configures no logging: no <script>.log file
  - _self_

hydra:
  run:
    dir: .                   # no outputs/<date>/<time>/ folder per run
  output_subdir: null        # no .hydra/ copy of the config
  job:
    chdir: false             # relative paths are from the launch dir
