# @package _global_
# Quick T1 profile: 5 datasets per cell, episodes capped at 300 steps (< 15 min on 2 cores for Linear).
profile_name: quick
max_steps_cap: 300
hydra:
  sweeper:
    params:
      rep: range(0,5)
