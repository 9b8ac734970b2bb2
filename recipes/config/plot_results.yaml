# Figures and Markdown tables of the T1 / T2 sweeps from their JSON rows (recipes/plot_results.py).
#   python recipes/plot_results.py profile=quick out=docs/figures tables=outputs/sweeps/tables_quick.md
defaults:
  - _self_
  - override hydra/job_logging: stdout

results: outputs/sweeps   # results_root of the sweeps
profile: quick            # results folder: <profile><tag>
out: docs/figures         # folder of the PNG files
mse_key: mse_confounded   # mse_confounded | mse_clean | trajectory_error_confounded | trajectory_error_clean
tables: null              # also write Markdown tables to this file
paired: true              # with tables: also the paired-by-seed comparisons with the baselines
paired_baselines: [bc, doubil]  # methods every other method is compared with (paired tables)

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
