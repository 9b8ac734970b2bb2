"""The main job: confounded demonstrations → Stage I (find the IV) → Stage II (C2L*, C2L, BC) → comparison.

Usage::

    python recipes/c2l.py                                   # Linear system, d=3, 20 trajectories (< 1 min)
    python recipes/c2l.py --env LunarLanderContinuous --max-steps 400 --scale 0.1 \
        --set actor.hidden_sizes=[256,256] --set discriminator.hidden_sizes=[256,256]
    python recipes/c2l.py --methods bc doubil residuil c2l c2l_star --seed 3

Defaults come from ``recipes/config/c2l.yaml``; every top-level key is a flag, nested keys
are set with ``--set section.key=value``. Logs (CSV) go to ``outputs/c2l/``.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from utils import linear_gain_error, load_config, run_stage1, train_policy  # noqa: E402

from torchrl.record.loggers.csv import CSVLogger  # noqa: E402

from c2l_rl import (  # noqa: E402
    collect_demonstrations,
    evaluate_policy,
    load_expert,
)
from c2l_rl.data.demonstrations import format_summary, summarize_demonstrations  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    cfg = load_config("c2l", argv, description=__doc__.splitlines()[0])
    torch.set_num_threads(cfg["threads"])
    torch.manual_seed(cfg["seed"])
    env_name, env_kwargs, seed = cfg["env"], dict(cfg["env_kwargs"] or {}), cfg["seed"]
    logger = CSVLogger(exp_name=f"{env_name}_seed{seed}", log_dir=cfg["logger_dir"])
    confounding = {"duration": cfg["duration"], "distribution": cfg["distribution"], "scale": cfg["scale"]}
    start = time.perf_counter()

    # 1. Confounded demonstrations of the shipped expert.
    expert = load_expert(env_name, **env_kwargs)
    env = env_name if not env_kwargs else (lambda: __import__("c2l_rl").make_env(env_name, **env_kwargs))
    data = collect_demonstrations(
        env, expert, cfg["num_trajectories"], max_steps=cfg["max_steps"], seed=seed,
        num_envs=cfg["num_envs"], confounding=confounding, progress=cfg["progress"],
    )
    print(f"== Demonstrations: {env_name}, k-TCN d={cfg['duration']} {cfg['distribution']} scale={cfg['scale']}")
    print(format_summary(summarize_demonstrations(data)))

    # 2. Stage I: the nearest past state that passes the AB criterion.
    search, stage1 = run_stage1(data, cfg, env_name, seed)
    group = f", votes of >= {stage1['group_steps']} steps" if stage1.get("group_steps") else ""
    print(f"\n== Stage I ({stage1['regression']} IV regression, {stage1['aggregate']} test{group}): valid instrument s_(t-k) with k = {search.lag} "
          f"(true nearest valid lag d-1 = {cfg['duration'] - 1})")
    print(search)

    # 3. Stage II: every requested method, then the evaluation against the clean expert.
    expert_gain = load_expert(env_name, **env_kwargs).module.gain if env_name == "Linear" else None
    rows, bc_policy = [], None
    for method in cfg["methods"]:
        if method in ("c2l", "c2l_star") and search.lag is None:
            print(f"skipping {method}: Stage I rejected every lag, so there is no instrument to use")
            continue
        actor, log = train_policy(method, data, lag=search.lag, env_name=env_name, cfg=cfg, seed=seed,
                                  env_kwargs=env_kwargs, bc_policy=bc_policy, logger=logger,
                                  progress=cfg["progress"])
        if method == "bc":
            bc_policy = actor
        result = evaluate_policy(actor, env_name, expert=expert, episodes=cfg["eval_episodes"],
                                 seed=cfg["eval_seed"], confounding=confounding, env_kwargs=env_kwargs,
                                 max_steps=cfg["eval_max_steps"])
        metrics = result.as_dict()
        row = {"method": method, "lag": None if method == "bc" else (1 if method in ("doubil", "residuil") else search.lag)}
        row.update({key: metrics[key] for key in TABLE_METRICS if key in metrics})
        row["train_s"] = log.seconds
        if expert_gain is not None:
            row["gain_error"] = linear_gain_error(actor, expert_gain)
        rows.append(row)
        for key, value in {**metrics, **row}.items():
            if isinstance(value, float):
                logger.log_scalar(f"eval/{method}/{key}", value)

    print(f"\n== Stage II: policies vs the clean expert ({cfg['eval_episodes']} eval episodes, seed {cfg['eval_seed']})")
    print(format_table(rows))
    print(f"\ntotal wall time {time.perf_counter() - start:.1f} s; logs in {logger.log_dir}")
    return {"lag": search.lag, "rows": rows}


#: Evaluation columns of the comparison table (all of ``PolicyEvaluation.as_dict()`` goes to the logger).
TABLE_METRICS = ("mse_clean", "mse_confounded", "trajectory_error_clean", "J", "J_std", "J_normalized")


def format_table(rows: list[dict]) -> str:
    """A fixed-width table of the evaluation rows (only the columns every row has)."""
    if not rows:
        return "(no policies trained)"
    columns = [c for c in rows[0] if all(c in r for r in rows)]
    cells = [[_fmt(r[c]) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(columns, widths))]
    lines += ["  ".join(v.rjust(w) for v, w in zip(row, widths)) for row in cells]
    return "\n".join(lines)


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return "-" if value is None else str(value)


if __name__ == "__main__":
    main()
