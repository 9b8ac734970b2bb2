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

# Per-env confounding scale (std of u, before the weights). The recorded `action` is the commanded
# one (expert + confounding), so clipping at the action bounds only changes the executed action and
# the dynamics: the additive model a_t = pi(s_t) + noise that Stage I and II rely on still holds.
# A stronger confounder makes invalid lags easier to detect against the IV regression's own
# approximation error (measured, d = 3, N = 10, RESULTS.md T1): HalfCheetah at scale 0.1 every lag is
# rejected, at 0.5 the vote over trajectories is right in 9/10. Clipped share of action entries with
# the experts of 2026-12-12 (d = 3, unit weights): LunarLander 0.1: 5%, 0.5: 34%; HalfCheetah 0.5:
# 39%; Ant 0.5: ~15%, 1.0: 58%. Linear is unbounded (never clips).
default_scales:
  Linear: 0.5
  LunarLanderContinuous: 0.1
  HalfCheetahBullet: 0.5
  AntBullet: 0.5
