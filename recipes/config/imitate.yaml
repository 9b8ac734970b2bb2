# One imitation method (recipes/imitate.py); everything else as in the main job (c2l.yaml).
#   python recipes/imitate.py method=c2l_star
#   python recipes/imitate.py method=doubil env=LunarLanderContinuous num_trajectories=30
#   python recipes/imitate.py data=data/demos/ll method=c2l      # a dataset saved by collect_demos.py
defaults:
  - c2l
  - _self_

method: c2l_star      # bc | doubil | residuil | c2l | c2l_star | dml_il | dml_il_true
data: null            # a dataset directory saved by recipes/collect_demos.py; null = collect one
lag: null             # instrument lag for c2l / c2l_star / dml_il; null = run Stage I (dml_il_true: d - 1)
save_policy: null     # where to save the trained policy (c2l_rl.load_policy); null: <run dir>/policy_<method>.pt

hydra:
  run:
    dir: outputs/imitate/${env}_${method}_seed${seed}_${now:%Y-%m-%d_%H-%M-%S}
