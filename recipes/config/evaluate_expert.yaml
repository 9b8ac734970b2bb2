# A shipped expert against a uniformly random policy (recipes/evaluate_expert.py), and its README row.
#   python recipes/evaluate_expert.py env=HalfCheetahBullet
#   python recipes/evaluate_expert.py env=HalfCheetahBullet write=true    # store J_expert / J_random in the JSON
#   python recipes/evaluate_expert.py env=AntBullet export=true write=true # export runs/<env>/best_actor.pt first
defaults:
  - _self_
  - env: null         # required: a gym env with a shipped expert (config/env/<name>.yaml), e.g. env=HalfCheetahBullet
  - override hydra/job_logging: stdout

episodes: 20
seed: 0               # episode i is seeded seed + i
max_steps: 1000
backend: make_env     # make_env (c2l_rl.make_env envs) | gym (plain torchrl GymEnv)
write: false          # store J_expert and J_random in c2l_rl/experts/weights/<env>.json
export: false         # first copy runs/<env>/best_actor.pt into c2l_rl/experts/weights

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
