# T1 — IV identification accuracy (recipes/sweep_iv.py).
# One Hydra job = one cell (env, duration d, distribution, N trajectories, rep). Run a study with
#   python recipes/sweep_iv.py -m env=Linear study=trajectories profile=quick
# (studies: trajectories | durations | distributions | tcn2; profiles: quick | full). Groups live in
# config/sweep/{env,iv/study,iv/profile}/. Results: <results_root>/iv/<profile><tag>/<env>/<cell>.json.
defaults:
  - _self_
  - env: Linear
  - study: trajectories
  - profile: quick
  - override hydra/launcher: joblib_local   # joblib, n_jobs=2 (sweep_utils.register_config_groups)

# ---- the cell (swept by the study and profile groups, or on the command line)
env: ???
duration: 3               # d: every confounder acts on d consecutive actions; the valid lags are k >= d-1
distribution: normal      # of the confounders u (c2l_rl.noise.DISTRIBUTIONS)
num_trajectories: 50      # N: the first N trajectories of the cell's dataset
rep: 0                    # independent dataset index: dataset seed = seed + rep
# ---- data (env facts come from the env group)
seed: 0
max_trajectories: 50      # datasets are collected once at this N and reused for every smaller N
scale: ???
max_steps: ???
max_steps_cap: null       # the quick profile caps episode length
num_envs: 1
env_kwargs: {}
# ---- Stage I (find_valid_iv)
max_lag: 8                # w: lags 1..w are tested (covers d - 1 = 6 at d = 7)
regression: linear        # linear | nonlinear (the env group picks)
aggregate: pooled          # pooled | episodes (one test per trajectory, plurality vote; the env group picks)
alpha: null               # null = find_valid_iv's default level (0.01)
instrument: state_action  # state_action (default) | state (the paper's z = s_{t-k})
# ---- bookkeeping
study: custom
profile_name: custom
tag: ""                   # appended to the results folder name, e.g. tag=_alpha05
results_root: outputs/sweeps
data_root: outputs/sweeps/data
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
