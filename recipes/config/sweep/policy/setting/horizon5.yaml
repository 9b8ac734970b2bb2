# @package _global_
# DML-IL's long-horizon regime with d = 5: the equal-weight average of the last d Gaussian confounders
# (c_j = 1/sqrt(d): its std does not grow with d). The lag-1 baselines are invalid here; dml_il_true gets d - 1.
setting: horizon5
duration: 5
distribution: normal
confounder_weights: normalized
confounder_factor: 1.0
action_noise_factor: 0.0
max_lag: 9
hydra:
  sweeper:
    params:
      method: bc,residuil,c2l_star,dml_il,dml_il_true
