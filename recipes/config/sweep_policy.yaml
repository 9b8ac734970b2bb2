# T2 — policy learning (recipes/sweep_policy.py).
# One Hydra job = one cell (env, setting, method, N trajectories, seed). Run a setting with
#   python recipes/sweep_policy.py -m env=Linear setting=confounded profile=quick
# (settings: confounded | unconfounded | tcn2; profiles: quick | full). Groups live in
# config/sweep/{env,policy/setting,policy/profile}/. Results: <results_root>/policy/<profile><tag>/<env>/<cell>.json.
defaults:
  - _self_
  - env: Linear
  - setting: confounded
  - profile: quick
  - override hydra/launcher: joblib_local   # joblib, n_jobs=2 (sweep_utils.register_config_groups)

# ---- the cell
env: ???
method: bc                # bc | doubil | residuil | c2l | c2l_star
num_trajectories: 50      # N: the first N trajectories of the seed's dataset
seed: 0                   # dataset seed, training seed
# ---- data: the setting group sets duration and the two noise factors, the env group the base scale
setting: custom
duration: 3
distribution: normal
scale: ???                # the env's confounder std
confounder_factor: 1.0    # confounder std = scale * confounder_factor (0: unconfounded)
action_noise_factor: 0.0  # i.i.d. action noise std e_t = scale * action_noise_factor
max_trajectories: 50      # datasets are collected once at this N and reused for every smaller N
max_steps: ???
max_steps_cap: null
num_envs: 1
env_kwargs: {}
# ---- Stage I (for c2l and c2l_star; doubil / residuil always use lag 1)
max_lag: 8
regression: linear
aggregate: pooled          # pooled | episodes (one test per trajectory, plurality vote; the env group picks)
alpha: null
instrument: state_action
# ---- Stage II (recipes/utils.py train_policy; env groups override the network and optimiser)
actor:
  hidden_sizes: []
  activation: relu
discriminator:
  hidden_sizes: []
  activation: relu
train:
  steps: 3000
  batch_size: 256
  lr: 3.0e-3
  weight_decay: 0.0
  log_every: 100
minimax:
  lr: 3.0e-3
  betas: [0.0, 0.01]
  lr_schedule: constant   # constant | linear (decay to 0 over train.steps)
  bc_coeff: 0.0
  discriminator_penalty: 0.0
resampling:
  num_samples: 2
  double_sample: true
  batch_size: 1024
# ---- evaluation (c2l_rl.evaluate_policy)
eval_episodes: 10
eval_seed: 1000           # evaluation episodes are seeded eval_seed, eval_seed + 1, ... (never a data seed)
# ---- bookkeeping
profile_name: custom
tag: ""
results_root: outputs/sweeps
data_root: outputs/sweeps/data
threads: 1
progress: false

hydra:
  sweep:
    dir: outputs/sweeps/multirun/policy/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  run:
    dir: outputs/sweeps/run/policy/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
