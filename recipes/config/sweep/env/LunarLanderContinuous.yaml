# @package _global_
# LunarLanderContinuous (gymnasium LunarLander-v3) with the shipped SAC expert.
env: LunarLanderContinuous
env_kwargs: {}
scale: 0.1            # keeps clipping at the [-1, 1] action bounds rare (a few % of entries)
max_steps: 1000       # the env's own limit; most expert episodes end earlier (landing or crash)
num_envs: 5           # SerialEnv of 5 envs collecting together
regression: linear    # Stage I's l(.) (measured choice, RESULTS.md T1)
aggregate: episodes   # one test per trajectory, plurality vote
actor:
  hidden_sizes: [256, 256]
discriminator:
  hidden_sizes: [256, 256]
train:
  steps: 20000
  lr: 3.0e-4
  weight_decay: 1.0e-3
minimax:
  # Swamy et al.'s lr 5e-5 is for 5e4 iterations; at 3000 steps it leaves the game unconverged. A probe
  # (c2l_star, N=30, seed 0, profile standard) gave MSE / J_norm: 5e-5 0.205 / 0.21, 3e-4 0.216 / 0.45,
  # 1e-3 0.239 / 0.46, 1e-3 decayed 0.183 / 0.28, 3e-3 decayed linearly to 0: 0.169 / 0.49.
  lr: 3.0e-3
  lr_schedule: linear
  discriminator_penalty: 1.0e-3
resampling:
  batch_size: 256    # x num_samples rows per step through a 256x256 MLP (1024 costs ~4x more CPU)
