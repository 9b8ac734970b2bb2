# @package _global_
# The Linear ground-truth system (LQR expert, Gaussian state noise).
env: Linear
env_kwargs: {}
scale: 0.5            # std of the confounder u (collect_demos.yaml's default_scales)
max_steps: 200        # the env's own episode length
num_envs: 50          # the Linear env is vectorised: all 50 trajectories are collected at once
regression: linear    # Stage I's l(.): the expert is linear
aggregate: pooled     # one test on all pairs
# Stage II: the linear policy class is the truth here.
actor:
  hidden_sizes: []
discriminator:
  hidden_sizes: []
train:
  steps: 3000
