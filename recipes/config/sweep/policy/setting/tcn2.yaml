# @package _global_
# The paper's introduction figure: Swamy et al.'s 2-TCN (d = 2), where lag 1 is a valid instrument,
# for the baselines; compare with their rows of setting=confounded (d = 3).
setting: tcn2
duration: 2
distribution: normal
confounder_factor: 1.0
action_noise_factor: 0.0
hydra:
  sweeper:
    params:
      method: bc,doubil,residuil
