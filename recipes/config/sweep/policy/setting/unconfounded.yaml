# @package _global_
# Unconfounded demonstrations: no confounder (its scale is 0); the expert's actions carry i.i.d.
# noise e_t of the env's confounder std instead, so the data are not noise-free copies of the
# expert (on Linear a noise-free dataset makes every IV residual exactly zero).
setting: unconfounded
duration: 3
distribution: normal
confounder_factor: 0.0
action_noise_factor: 1.0
hydra:
  sweeper:
    params:
      method: bc,doubil,residuil,c2l,c2l_star,dml_il,dml_il_true
