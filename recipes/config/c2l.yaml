# Main job: collect confounded demonstrations, find the instrument (Stage I), train
# C2L*, C2L and BC (Stage II) and compare them against the clean expert.
env: Linear                 # Linear | LunarLanderContinuous | HalfCheetahBullet | AntBullet
env_kwargs: {}              # e.g. {state_dim: 3, action_dim: 2} for Linear
seed: 0
num_trajectories: 20
max_steps: 200              # episode length limit of the demonstrations
num_envs: 1                 # batched envs for collection
# k-TCN confounding (ConfoundingNoise)
duration: 3
distribution: laplace
scale: 0.5
# Stage I
max_lag: 6
regression: auto            # l(.): linear | nonlinear | auto (stage1_defaults below)
aggregate: auto             # pooled (one test on all pairs) | episodes (one test per trajectory, plurality) | auto
group_steps: null           # with aggregate=episodes: pool trajectories into votes of >= this many steps (auto: stage1_defaults)
# Per env, measured with the shipped experts (d = 3; see RESULTS.md, T1): a nonparametric l is never
# exact, and on all pairs pooled its error is detected at every lag; per trajectory it is not.
stage1_defaults:
  Linear: {regression: linear, aggregate: pooled}
  LunarLanderContinuous: {regression: linear, aggregate: episodes}
  HalfCheetahBullet: {regression: linear, aggregate: episodes, group_steps: 1500}
  AntBullet: {regression: linear, aggregate: episodes, group_steps: 3000}
alpha: null                 # null = find_valid_iv's default level
# Stage II
methods: [bc, c2l_star, c2l]
actor:
  hidden_sizes: []          # [] = linear policy class (the truth for Linear); e.g. [256, 256]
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
  betas: [0.0, 0.99]        # with a linear lr decay the optimistic steps converge (Swamy et al.: (0, 0.01), constant)
  lr_schedule: linear
  bc_coeff: 0.0
  discriminator_penalty: 0.0
resampling:
  num_samples: 2
  double_sample: true
  batch_size: 1024
# evaluation
eval_episodes: 5
eval_max_steps: 200
eval_seed: 1000
threads: 1
logger_dir: outputs/c2l
progress: true
