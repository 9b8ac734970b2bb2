# @package _global_
# Confounded demonstrations: k-TCN with d = 3 (the paper's default), Gaussian confounders.
setting: confounded
duration: 3
distribution: normal
confounder_factor: 1.0
action_noise_factor: 0.0
hydra:
  sweeper:
    params:
      method: bc,doubil,residuil,c2l,c2l_star,dml_il,dml_il_true
