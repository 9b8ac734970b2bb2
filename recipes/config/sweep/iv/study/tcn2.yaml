# @package _global_
# T1, Swamy et al.'s 2-TCN: d = 2, so lag 1 (the immediate past state) is already valid.
study: tcn2
duration: 2
distribution: normal
hydra:
  sweeper:
    params:
      num_trajectories: 10,20,30,40,50
