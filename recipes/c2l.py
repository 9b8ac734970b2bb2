"""The main job: confounded demonstrations → Stage I (find the IV) → Stage II (C2L*, C2L, BC) → comparison.

Usage (a Hydra app; config ``recipes/config/c2l.yaml``, per-env defaults ``config/env/<env>.yaml``)::

    python recipes/c2l.py                                   # Linear system, d=3, 20 trajectories (~30 s)
    python recipes/c2l.py seed=1 methods=[bc,c2l_star]
    python recipes/c2l.py env=HalfCheetahBullet             # the shipped SAC expert, 256x256 policies
    python recipes/c2l.py methods=[bc,doubil,residuil,c2l,c2l_star] train.steps=5000 logger=tensorboard
    python recipes/c2l.py --cfg job                         # print the composed config

Logs (``logger=csv`` by default), the result rows (``results.json``), each trained policy
(``policies/<method>.pt``, read back with ``c2l_rl.load_policy``), the report (``c2l.log``, the console
output with times) and Hydra's record of the config go to ``outputs/c2l/<env>_seed<seed>_<time>/``. A run whose
config is refused leaves no folder behind.
"""
from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig

from c2l_rl import (
    evaluate_policy,
    expert_reference,
    format_summary,
    lag_strength,
    load_expert,
    save_policy,
    summarize_demonstrations,
)
from c2l_rl._io import json_safe, write_json_atomic
from c2l_rl.experiments.cells import code_version
from c2l_rl.experiments.config import to_dict
from c2l_rl.experiments.inputs import check_main_job_config, collect, confounding, run_stage1, true_lag
from c2l_rl.experiments.loggers import log_scalars, make_logger, quiet_library_logs
from c2l_rl.training.methods import lag_source, linear_gain_error, method_lag, train_policy

if __package__:  # python -m recipes.c2l
    from . import utils
else:  # python recipes/c2l.py: recipes/ is on sys.path
    import utils

report = logging.getLogger("recipes.c2l")  # the run's report: console and c2l.log

#: Evaluation columns of the comparison table (all of ``PolicyEvaluation.as_dict()`` goes to the logger).
TABLE_METRICS = ("mse_clean", "mse_confounded", "trajectory_error_clean", "J", "J_std", "J_normalized")


#: Why the Linear table has ``cost_ratio`` instead of ``J_normalized``.
LINEAR_NOTE = ("Linear: J_normalized is left out. Uniform random actions on the open-loop unstable system cost "
               "millions per episode, so every policy would score 1.00; cost_ratio = J / J_expert is the "
               "policy's cost in units of the LQR expert's (1 = the expert).")


def instrument_strengths(data, lag: int | None) -> dict[int, dict[str, float]]:
    """The strength of ``s_{t-1}`` (DoubIL's instrument) and of Stage I's ``s_{t-k}``; empty without a lag."""
    if lag is None:
        return {}
    out = {}
    for k in sorted({1, lag}):
        strength = lag_strength(data, k)
        out[k] = {"weakest": strength.weakest, "median": strength.median, "cragg_donald": strength.cragg_donald}
    return out


def run(cfg: dict) -> dict:
    """Runs the main job on a resolved config; returns ``{"lag", "rows", "log_dir"}``.

    Each row holds the method, its lag, the evaluation metrics of :data:`TABLE_METRICS`, the training
    seconds and, on ``Linear``, the relative error of the learned gain against the LQR gain.
    """
    check_main_job_config(cfg)
    torch.set_num_threads(int(cfg["threads"]))
    quiet_library_logs()
    env_name, env_kwargs, seed = cfg["env"], dict(cfg["env_kwargs"] or {}), int(cfg["seed"])
    torch.manual_seed(seed)
    start = time.perf_counter()
    code = code_version()  # at the start: the checkout may move while the job runs
    log_dir = utils.output_dir(f"outputs/c2l/{env_name}_seed{seed}")
    logger = make_logger(cfg["logger"], name=f"{env_name}_seed{seed}", log_dir=log_dir, config=cfg)
    job_confounding = confounding(cfg)

    # 1. Confounded demonstrations of the shipped expert.
    data = collect(env_name, int(cfg["num_trajectories"]), max_steps=int(cfg["max_steps"]), seed=seed,
                   confounding=job_confounding, num_envs=int(cfg["num_envs"]), env_kwargs=env_kwargs,
                   progress=cfg["progress"])
    report.info(f"== Demonstrations: {env_name}, k-TCN d={cfg['duration']} {cfg['distribution']} "
                f"scale={cfg['scale']}")
    report.info(format_summary(summarize_demonstrations(data)))

    # 2. Stage I: the nearest past state that passes the AB criterion (only if a method needs it).
    lag, calibrated = None, None
    if any(lag_source(m) == "stage1" for m in cfg["methods"]):
        search = run_stage1(data, cfg, seed=seed)
        lag, calibrated = search.lag, search.calibrated
        report.info(f"\n== Stage I: valid instrument s_(t-k) with k = {lag} "
              f"(true nearest valid lag d-1 = {cfg['duration'] - 1})"
              + ("; the placebo check rejects, so do not trust this lag" if calibrated is False else ""))
        report.info(search)
    strength = instrument_strengths(data, lag)
    if strength:
        report.info("\n== Instrument strength (canonical correlations of s_t with s_(t-k); "
                    "a valid lag can still be weak)")
        for k, values in strength.items():
            report.info(f"   k = {k}{' (Stage I)' if k == lag else ''}: weakest {values['weakest']:.3f}, "
                  f"median {values['median']:.3f}, Cragg-Donald {values['cragg_donald']:.1f}")

    # 3. Stage II: every requested method, then the evaluation against the clean expert.
    expert = load_expert(env_name, **env_kwargs)
    expert_gain = expert.module.gain if env_name == "Linear" else None
    evaluation = dict(episodes=int(cfg["eval_episodes"]), seed=int(cfg["eval_seed"]), confounding=job_confounding,
                      env_kwargs=env_kwargs, max_steps=int(cfg["eval_max_steps"]), workers=int(cfg["eval_workers"]))
    reference = expert_reference(env_name, expert=expert, **evaluation)  # the expert's rollouts, shared by the methods
    rows, bc_policy = [], None
    for method in cfg["methods"]:
        given_lag = true_lag(cfg["duration"]) if lag_source(method) == "true" else lag
        if lag_source(method) == "stage1" and lag is None:
            report.info(f"skipping {method}: Stage I rejected every lag, so there is no instrument to use")
            continue
        actor, log = train_policy(method, data, lag=given_lag, env_name=env_name, cfg=cfg, seed=seed,
                                  env_kwargs=env_kwargs, bc_policy=bc_policy, logger=logger,
                                  progress=cfg["progress"], device=cfg["device"],
                                  compile=cfg["compile"])
        if method == "bc":
            bc_policy = actor
        save_policy(actor, log_dir / "policies" / f"{method}.pt", method=method, env_name=env_name,
                    lag=method_lag(method, given_lag), metadata=json_safe({"config": cfg, "code": code}))
        result = evaluate_policy(actor, env_name, expert=expert, reference=reference, progress=cfg["progress"],
                                 **evaluation)
        metrics = result.as_dict()
        row = {"method": method, "lag": method_lag(method, given_lag)}
        row.update({key: metrics[key] for key in TABLE_METRICS if key in metrics})
        if env_name == "Linear":
            row.pop("J_normalized", None)
            row["cost_ratio"] = metrics["J"] / metrics["J_expert"]
        row["train_s"] = log.seconds
        if expert_gain is not None:
            row["gain_error"] = linear_gain_error(actor, expert_gain)
        rows.append(row)
        log_scalars(logger, {**metrics, **row}, prefix=f"eval/{method}/")

    report.info(f"\n== Stage II: policies vs the clean expert ({cfg['eval_episodes']} eval episodes, "
          f"seed {cfg['eval_seed']})")
    report.info(utils.format_table(rows))
    if env_name == "Linear":
        report.info(LINEAR_NOTE)
    seconds = time.perf_counter() - start
    peak_mb = utils.peak_memory_mb()
    record = {"command": utils.command_line(), "code": code, "lag": lag, "stage1_calibrated": calibrated,
              "iv_strength": {str(k): v for k, v in strength.items()}, "rows": rows,
              "wall_s": seconds, "peak_memory_mb": peak_mb, "config": cfg}
    write_json_atomic(log_dir / "results.json", json_safe(record))
    report.info(f"\ntotal wall time {seconds:.1f} s, peak memory {peak_mb:.0f} MiB; "
                f"logs and results.json in {log_dir}")
    return {"lag": lag, "rows": rows, "log_dir": log_dir}


def _remove_run_folder() -> None:
    """Deletes this Hydra run's folder if it holds only Hydra's own files (a run refused at its config)."""
    folder = Path(HydraConfig.get().runtime.output_dir)
    if folder.is_dir() and {p.name for p in folder.iterdir()} <= {".hydra", f"{HydraConfig.get().job.name}.log"}:
        shutil.rmtree(folder)


@hydra.main(config_path="config", config_name="c2l", version_base=None)
def main(cfg) -> dict:
    cfg = to_dict(cfg)
    try:
        check_main_job_config(cfg)
    except ValueError:
        _remove_run_folder()
        raise
    return run(cfg)


if __name__ == "__main__":
    main()
