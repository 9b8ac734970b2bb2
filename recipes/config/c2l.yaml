# The main job (recipes/c2l.py): confounded demonstrations -> Stage I (find the instrument) -> Stage II
# (train each method) -> evaluation against the clean expert.
#   python recipes/c2l.py                                  # Linear, d = 3, 20 trajectories (~30 s)
#   python recipes/c2l.py seed=1 methods=[bc,c2l_star]
#   python recipes/c2l.py env=HalfCheetahBullet logger=tensorboard
defaults:
  - stage1
  - stage2
  - _self_
  - env: Linear       # per-env defaults (config/env/<name>.yaml): env, env_kwargs, scale, max_steps, num_envs, networks
  - logger: csv       # csv | tensorboard | wandb | mlflow | none
  - override hydra/job_logging: recipe   # messages on the console, with times in <run dir>/c2l.log

seed: 0
num_trajectories: 20
# k-TCN confounding (c2l_rl.ConfoundingNoise): a_t = pi_E(s_t) + sum_{j<d} u_{t-j}, u of std `scale` (env group)
duration: 3
distribution: laplace
# Stage II
methods: [bc, c2l_star, c2l]   # any of bc, doubil, residuil, c2l, c2l_star, dml_il, dml_il_true
# evaluation (c2l_rl.evaluate_policy): episode i is seeded eval_seed + i
eval_episodes: 5
eval_seed: 1000
eval_max_steps: ${max_steps}
threads: 1
device: cpu              # where the networks train (cuda, cuda:1, mps); rollouts and evaluation stay on the CPU
compile: false           # torch.compile the training losses (the first steps pay the compilation)
eval_workers: 1          # processes playing the evaluation's clean episodes at once (same episodes; 2 on 2 cores: 1.2x, rollouts.txt)
progress: true

hydra:
  run:
    dir: outputs/c2l/${env}_seed${seed}_${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
