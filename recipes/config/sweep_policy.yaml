# T2 — policy learning (recipes/sweep_policy.py).
# One Hydra job = one cell (env, setting, method, N trajectories, seed). Run a setting with
#   python recipes/sweep_policy.py -m env=Linear setting=confounded profile=quick
# (settings: confounded | unconfounded | tcn2; profiles: quick | standard | full). The env group is the
# shared config/env/; setting and profile live in config/sweep/policy/. Results: <results_root>/policy/<profile><tag>/<env>/<cell>.json.
defaults:
  - stage1
  - stage2
  - _self_
  - env: Linear
  - setting: confounded
  - profile: quick
  - override hydra/launcher: joblib_local   # config/hydra/launcher/joblib_local.yaml

# ---- the cell
method: bc                # bc | doubil | residuil | c2l | c2l_star | dml_il | dml_il_true
num_trajectories: 50      # N: the first N trajectories of the seed's dataset
seed: 0                   # dataset seed, training seed (one cell; the profiles set seeds instead)
seeds: null               # a list: one job per (env, setting, method, N) trains these seeds as one ensemble
# ---- data: the setting group sets duration and the two noise factors, the env group the base scale
setting: custom
duration: 3
distribution: normal
confounder_weights: ones  # ones (c_j = 1) | normalized (c_j = 1/sqrt(d): DML-IL's long-horizon average)
confounder_factor: 1.0    # confounder std = scale * confounder_factor (0: unconfounded)
action_noise_factor: 0.0  # i.i.d. action noise std e_t = scale * action_noise_factor
max_trajectories: 50      # datasets are collected once at this N and reused for every smaller N
max_steps_cap: null
# ---- Stage I (config/stage1.yaml; for c2l and c2l_star, doubil / residuil always use lag 1)
max_lag: 8
# ---- Stage II: c2l_rl.training.config.Stage2Config (the `stage2` default), the env group overrides the networks and optimisers
# ---- evaluation (c2l_rl.evaluate_policy)
eval_episodes: 10
eval_seed: 1000           # evaluation episodes are seeded eval_seed, eval_seed + 1, ... (never a data seed)
# ---- bookkeeping (never part of a cell's settings hash)
profile_name: custom
tag: ""
results_root: outputs/sweeps
data_root: outputs/sweeps/data
allow_dirty: false        # true: count rows computed from uncommitted code as finished
threads: 1
device: cpu              # where the networks train (cuda, cuda:1, mps); rollouts and evaluation stay on the CPU
compile: false           # torch.compile the training losses (the first steps pay the compilation)
eval_workers: 1          # processes playing the evaluation's clean episodes at once (same episodes; 2 on 2 cores: 1.2x, rollouts.txt)
progress: false

hydra:
  sweep:
    dir: outputs/sweeps/multirun/policy/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  run:
    dir: outputs/sweeps/run/policy/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
