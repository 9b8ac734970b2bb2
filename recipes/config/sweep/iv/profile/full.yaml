# @package _global_
# Full T1 profile: 10 independent datasets per cell (the issue's minimum), full-length episodes.
profile_name: full
max_steps_cap: null
hydra:
  sweeper:
    params:
      rep: range(0,10)
