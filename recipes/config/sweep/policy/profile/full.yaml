# @package _global_
# Full T2 profile: 5 seeds (the paper's), the env's training length, 20 evaluation episodes.
profile_name: full
max_steps_cap: null
eval_episodes: 20
hydra:
  sweeper:
    params:
      seeds: '[0,1,2,3,4]'   # one job (a method and N) trains these seeds as one ensemble
      num_trajectories: 10,20,30,40,50
