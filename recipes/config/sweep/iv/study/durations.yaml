# @package _global_
# T1 (ii): accuracy vs the confounding duration d, N = 50, Gaussian confounders.
study: durations
num_trajectories: 50
distribution: normal
hydra:
  sweeper:
    params:
      duration: 3,4,5,6,7
