# @package _global_
# Standard T2 profile (issue 5's table): 3 seeds, N in {10, 30, 50}, full-length episodes, 3000
# training steps, 10 evaluation episodes.
profile_name: standard
max_steps_cap: null
train:
  steps: 3000
eval_episodes: 10
hydra:
  sweeper:
    params:
      seeds: '[0,1,2]'   # one job (a method and N) trains these seeds as one ensemble
      num_trajectories: 10,30,50
