# T1 — IV identification accuracy (recipes/sweep_iv.py).
# One Hydra job = one cell (env, duration d, distribution, N trajectories, rep). Run a study with
#   python recipes/sweep_iv.py -m env=Linear study=trajectories profile=quick
# (studies: trajectories | durations | distributions | tcn2; profiles: quick | full). The env group is the
# shared config/env/; study and profile live in config/sweep/iv/. Results: <results_root>/iv/<profile><tag>/<env>/<cell>.json.
defaults:
  - stage1
  - _self_
  - env: Linear
  - study: trajectories
  - profile: quick
  - override hydra/launcher: joblib_local   # config/hydra/launcher/joblib_local.yaml

# ---- the cell (swept by the study and profile groups, or on the command line)
duration: 3               # d: every confounder acts on d consecutive actions; the valid lags are k >= d-1
distribution: normal      # of the confounders u (c2l_rl.noise.DISTRIBUTIONS)
confounder_weights: ones  # ones (c_j = 1) | normalized (c_j = 1/sqrt(d): DML-IL's long-horizon average)
num_trajectories: 50      # N: the first N trajectories of the cell's dataset
rep: 0                    # independent dataset index: dataset seed = seed + rep
# ---- data (env, scale, max_steps, num_envs come from the env group)
seed: 0
max_trajectories: 50      # datasets are collected once at this N and reused for every smaller N
max_steps_cap: null       # the quick profile caps episode length
# ---- Stage I (config/stage1.yaml)
max_lag: 8                # w: lags 1..w are tested (covers d - 1 = 6 at d = 7)
# ---- bookkeeping (never part of a cell's settings hash)
study: custom
profile_name: custom
tag: ""                   # appended to the results folder name, e.g. tag=_alpha05
results_root: outputs/sweeps
data_root: outputs/sweeps/data
allow_dirty: false        # true: count rows computed from uncommitted code as finished
threads: 1
progress: false           # tqdm bar while a job collects its dataset

hydra:
  sweep:
    dir: outputs/sweeps/multirun/iv/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  run:
    dir: outputs/sweeps/run/iv/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
