"""T1 — IV identification accuracy of Stage I (``find_valid_iv``), as a resumable Hydra multirun.

One Hydra job is one cell ``(env, d, distribution, N, rep)``: it loads (or collects once, for
every ``N`` of the sweep) the ``rep``-th confounded dataset, runs the AB criterion on its first
``N`` trajectories and writes one JSON row with the chosen lag, whether it is *exact*
(``lag == d - 1``, the nearest valid instrument) and *valid* (``lag >= d - 1``), and the p-values.

Usage (from the repository root; ``nice`` because CPUs are shared)::

    # one study of T1, locally, two jobs at a time (joblib launcher)
    nice -n 5 python recipes/sweep_iv.py -m env=Linear study=trajectories profile=quick
    # the whole of T1 for one env
    for s in trajectories durations distributions tcn2; do
        nice -n 5 python recipes/sweep_iv.py -m env=LunarLanderContinuous study=$s profile=full; done
    # one cell, no multirun
    python recipes/sweep_iv.py env=Linear num_trajectories=20 rep=3
    # on SLURM (hydra-submitit-launcher installed): the same command, another launcher
    python recipes/sweep_iv.py -m env=AntBullet study=durations profile=full hydra/launcher=submitit_slurm

A re-run skips the cells whose row exists with the same settings and was computed from committed code
(rows from an uncommitted tree, ``code`` ending in ``+dirty``, are recomputed; ``allow_dirty=true`` keeps
them); ``python recipes/plot_results.py`` turns the rows into figures.
"""
from __future__ import annotations

import logging
import time
import warnings

import hydra

if __package__:  # python -m recipes.sweep_iv, or imported as recipes.sweep_iv
    from . import sweep_cells, utils
else:  # python recipes/sweep_iv.py: recipes/ is on sys.path
    import sweep_cells
    import utils

log = logging.getLogger("sweep_iv")

#: Config keys that are the cell's coordinates.
CELL_KEYS = ("env", "duration", "confounder_weights", "distribution", "num_trajectories", "rep")
#: Config keys that do not change a cell's numbers: the study that asked for it (studies share
#: cells, e.g. d=3 normal N=50), and the shared env group's Stage II sections.
IGNORED_KEYS = ("study", *sweep_cells.STAGE2_SECTIONS)

sweep_cells.register_sweep_groups("iv")


def cell_name(cfg) -> str:
    """The result file's stem: ``d3_normal_N20_rep4`` (``d10_normalized_normal_N50_rep0`` for c_j = 1/sqrt(d))."""
    weights = cfg.get("confounder_weights", "ones")
    tag = "" if weights == "ones" else f"_{weights}"
    return f"d{cfg['duration']}{tag}_{cfg['distribution']}_N{cfg['num_trajectories']}_rep{cfg['rep']}"


def identify(cfg: dict) -> dict:
    """Runs Stage I on the cell's data and returns the measured entries of its row."""
    d = int(cfg["duration"])
    if d < 2:
        raise ValueError(f"duration must be >= 2 for T1 (a valid lag k >= d - 1 >= 1 exists), got {d}.")
    if cfg["max_lag"] < d - 1:
        raise ValueError(f"max_lag={cfg['max_lag']} cannot reach the first valid lag d - 1 = {d - 1}; raise max_lag.")
    seed = int(cfg["seed"]) + int(cfg["rep"])
    spec = sweep_cells.dataset_spec(cfg, duration=d, distribution=cfg["distribution"], scale=cfg["scale"],
                                    seed=seed)
    data, path, collect_s = sweep_cells.get_demonstrations(spec, sweep_cells.absolute(cfg["data_root"]),
                                                           progress=cfg["progress"])
    subset = sweep_cells.first_trajectories(data, int(cfg["num_trajectories"]))
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="find_valid_iv: ")  # recorded as lag=None
        result = utils.run_stage1(subset, cfg, seed=seed)
    stage1_s = time.perf_counter() - start
    lag = result.lag
    log.info("%s d=%d %s N=%d rep=%d: lag %s (nearest valid %d) in %.2f s", cfg["env"], d, cfg["distribution"],
             cfg["num_trajectories"], cfg["rep"], lag, d - 1, stage1_s)
    return {
        "lag": lag,
        "true_lag": d - 1,
        "exact": lag == d - 1,
        "valid": lag is not None and lag >= d - 1,
        "p_values": result.p_values,
        "alpha": result.alpha,
        "placebo_p_value": result.placebo_p_value,
        "calibrated": result.calibrated,
        "regression": result.regression,  # the class of l used (regression="auto" chooses it per dataset)
        "regression_losses": result.regression_losses,
        "regression_fallback": result.selection.fallback if result.selection is not None else None,
        "num_pairs": result.num_pairs,
        "num_steps": int(subset.get(("collector", "mask")).sum()),
        "dataset_seed": seed,
        "dataset": spec.key,
        "collect_s": collect_s,
        "stage1_s": stage1_s,
    }


@hydra.main(config_path="config", config_name="sweep_iv", version_base=None)
def main(cfg) -> dict:
    return sweep_cells.run_cell(cfg, sweep="iv", cell_keys=CELL_KEYS, ignore_keys=IGNORED_KEYS,
                                name=cell_name(cfg), compute=identify)


if __name__ == "__main__":
    main()
