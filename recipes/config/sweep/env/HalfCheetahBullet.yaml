# @package _global_
# HalfCheetahBullet (pybullet_envs_gymnasium) with the shipped SAC expert.
env: HalfCheetahBullet
env_kwargs: {}
scale: 0.1            # keeps clipping at the [-1, 1] action bounds rare
max_steps: 1000       # the env's own limit
num_envs: 5           # SerialEnv of 5 envs collecting together
regression: nonlinear # sieve 2SLS: the expert is an MLP
actor:
  hidden_sizes: [256, 256]
discriminator:
  hidden_sizes: [256, 256]
train:
  steps: 20000
  lr: 3.0e-4
  weight_decay: 5.0e-3
minimax:
  lr: 5.0e-5
  discriminator_penalty: 1.0e-3
