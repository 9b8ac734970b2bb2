# Train one imitation method; everything else as in the main job (c2l.yaml).
inherit: c2l
method: c2l_star            # bc | doubil | residuil | c2l | c2l_star
data: null                  # a dataset saved by recipes/collect_demos.py; null = collect one
lag: null                   # instrument lag for c2l / c2l_star; null = run Stage I
save_policy: null           # where to save the trained actor's state_dict
logger_dir: outputs/imitate
