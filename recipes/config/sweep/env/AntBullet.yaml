# @package _global_
# AntBullet (pybullet_envs_gymnasium) with the shipped SAC expert.
env: AntBullet
env_kwargs: {}
scale: 0.5            # a strong confounder; clipping at the bounds only touches the executed action
max_steps: 1000       # the env's own limit
num_envs: 5           # SerialEnv of 5 envs collecting together
regression: linear    # Stage I's l(.) (measured choice, RESULTS.md T1)
aggregate: episodes   # votes over groups of whole trajectories,
group_steps: 3000     # >= 3000 steps each (probe on quick datasets, 300-step episodes, d = 2 and 3, N = 10/30/50,
                      # 3 reps: 18/18 exact; pooled nonlinear l 9/18, these groups with the nonlinear l 10/18)
actor:
  hidden_sizes: [256, 256]
discriminator:
  hidden_sizes: [256, 256]
train:
  steps: 20000
  lr: 3.0e-4
  weight_decay: 5.0e-3
minimax:              # as LunarLander's (probe there): 5e-5 leaves the game unconverged in 1e3-1e4 steps
  lr: 3.0e-3
  lr_schedule: linear
  discriminator_penalty: 1.0e-3
resampling:
  batch_size: 32     # pybullet envs in the rollout SerialEnv: each costs ~0.15 s to build (256 of them: ~35 s
                     # per cell) while throughput is ~220 rollouts/s for any batch of 16-64 (one process)
