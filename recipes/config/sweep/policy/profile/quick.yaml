# @package _global_
# Quick T2 profile: 3 seeds, 1000 training steps, 3 evaluation episodes, episodes capped at 200 steps.
profile_name: quick
max_steps_cap: 200
train:
  steps: 1000
eval_episodes: 3
hydra:
  sweeper:
    params:
      seeds: '[0,1,2]'   # one job (a method and N) trains these seeds as one ensemble
      num_trajectories: 10,20,30,40,50
