# @package _global_
# T1 (i): accuracy vs the number of trajectories N, d = 3, Gaussian confounders.
study: trajectories
duration: 3
distribution: normal
hydra:
  sweeper:
    params:
      num_trajectories: 10,20,30,40,50
