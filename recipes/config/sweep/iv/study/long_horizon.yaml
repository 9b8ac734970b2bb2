# @package _global_
# T1 in DML-IL's long-horizon regime: every action carries the equal-weight average of the last d Gaussian
# confounders (c_j = 1/sqrt(d), so the confounder's std does not depend on d), d = 5, 10, 20, N = 50.
# The first valid lag is d - 1 = 19 at d = 20, so the search goes to max_lag = 24.
study: long_horizon
num_trajectories: 50
distribution: normal
confounder_weights: normalized
max_lag: 24
hydra:
  sweeper:
    params:
      duration: 5,10,20
