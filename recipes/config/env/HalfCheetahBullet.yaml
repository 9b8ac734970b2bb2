# @package _global_
# HalfCheetahBullet (pybullet_envs_gymnasium) with the shipped SAC expert.
env: HalfCheetahBullet
env_kwargs: {}
scale: 0.5            # a strong confounder; clipping at the bounds only touches the executed action
max_steps: 1000       # the env's own limit
num_envs: 5           # SerialEnv of 5 envs collecting together
actor:
  hidden_sizes: [256, 256]
discriminator:
  hidden_sizes: [256, 256]
train:
  steps: 20000
  lr: 3.0e-4
  weight_decay: 1.0e-4  # the held-out imitation-loss choice on calibration data (benchmarks/bench_stage2_regime.py,
                        # benchmarks/results/stage2_diagnosis.md); it was 5e-3, which capped BC on clean data
minimax:
  lr: 1.0e-3           # the held-out-violation choice (c2l_rl.training.config.MinimaxConfig)
  weight_decay: 1.0e-4  # both players; the held-out moment-violation choice on calibration data (issue 27, 2a:
                        # benchmarks/bench_stage2_game.py, benchmarks/results/stage2_diagnosis.md); 5e-3 made the
                        # game end worse than its BC start
  discriminator_penalty: 1.0e-3
resampling:
  batch_size: 32      # pybullet envs in the rollout SerialEnv: each holds its own physics server (~20 MB) and
                      # costs ~0.15 s to build, while throughput is ~220 rollouts/s for any batch of 16-64
