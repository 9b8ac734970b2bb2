# @package _global_
# T1 (iii): accuracy vs the confounder distribution (c2l_rl.noise.DISTRIBUTIONS), N = 50, d = 3.
study: distributions
num_trajectories: 50
duration: 3
hydra:
  sweeper:
    params:
      distribution: normal,uniform,gamma,exponential,lognormal,beta,laplace,student_t
