# A SAC expert for one gym env (recipes/train_expert.py), resumable; the best actor is exported into the
# package. The SAC settings are the `expert` group: config/expert/<env>.yaml.
#   python recipes/train_expert.py expert=HalfCheetahBullet                  # fresh run in runs/<env>/
#   python recipes/train_expert.py expert=HalfCheetahBullet resume=true      # continue from its checkpoint
#   python recipes/train_expert.py expert=LunarLanderContinuous expert.lr=5e-4 expert.total_frames=400000
#   python recipes/train_expert.py expert=AntBullet export_only=true         # copy the best actor into the package
defaults:
  - _self_
  - expert: null       # required: expert=<env> (config/expert/<env>.yaml)
  - logger: csv
  - override hydra/job_logging: stdout

resume: false         # continue runs/<env>/checkpoint.pt (networks, optimisers, counters, logger)
run_dir: null         # null = runs/<env>
export_only: false    # only copy the run's best actor into c2l_rl/experts/weights and exit
threads: 1

hydra:                # the run folder (runs/<env>/) is the recipe's own; Hydra writes nothing
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
