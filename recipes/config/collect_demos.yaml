# Confounded demonstrations: recipes/collect_demos.py.
# Every top-level key is a flag (--num-trajectories 50, --scale 0.3, ...).
env: Linear
num_trajectories: 20
duration: 3              # d: each confounder acts on d consecutive actions (2 = Swamy et al.'s TCN)
distribution: normal     # normal, uniform, gamma, exponential, lognormal, beta, laplace, student_t
scale: null              # std of the confounder u; null = default_scales[env]
weights: null            # c_0..c_{d-1} (null = all ones), e.g. --weights "[0.1, 8.0]"
action_noise_scale: 0.0  # independent action noise e_t (0 = off)
shared: true             # one confounder for all action dims
max_steps: null          # episode limit; null = the env's own (Linear 200, gym envs 1000)
seed: 0
num_envs: 1              # batched envs collecting at once (confounding on the outer env)
parallel: false          # batch with ParallelEnv (processes) instead of SerialEnv
out: null                # dataset directory; null = data/demos/<env>_d<duration>_<distribution>_n<N>_s<seed>
overwrite: false
progress: true

# Per-env confounding scale (std of u, before the weights). Heavy clipping breaks the additive
# model Stage I relies on (a_t = pi(s_t) + noise): keep the share of clipped action entries
# small. Measured with the experts shipped on 2026-12-12 (still training; d = 3, unit weights,
# 3 trajectories of <= 300 steps; the summary prints clipped_fraction, re-check after retraining):
#   LunarLanderContinuous  scale 0.05: 2.6%   0.1: 2.6%   0.2: 6.6%   0.3: 15%
#   HalfCheetahBullet      scale 0.05: 6.5%   0.1: 7.8%   0.2: 15%    0.3: 24%  (expert near its bounds)
#   AntBullet              scale 0.1: 0.0%    0.2: 0.1%   0.3: 4.4%
# Linear is unbounded (never clips).
default_scales:
  Linear: 0.5
  LunarLanderContinuous: 0.1
  HalfCheetahBullet: 0.1
  AntBullet: 0.2
