# Stage I on a saved dataset or fresh demonstrations (recipes/find_iv.py): per-lag table and p-value plot.
#   python recipes/find_iv.py                                  # fresh Linear data, d = 3 (valid lag 2)
#   python recipes/find_iv.py duration=5 distribution=laplace
#   python recipes/find_iv.py env=LunarLanderContinuous data=data/demos/LunarLanderContinuous_d3_normal_n20_s0 instrument=state
defaults:
  - stage1
  - env: Linear       # the env of fresh demonstrations
  - _self_            # after env: this file's max_steps (1000) beats Linear's 200

data: null            # dataset directory (c2l_rl.save_demonstrations; pass its env=); null = collect fresh demonstrations
max_lag: 8            # w: lags 1..w are tested
seed: 0
plot: true            # write p_values.png (p-value vs lag) into the run folder
# fresh demonstrations (when data is null)
num_trajectories: 20
max_steps: 1000
duration: 3           # d: the nearest valid lag is d - 1
distribution: uniform
progress: false

hydra:
  run:
    dir: outputs/find_iv/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
