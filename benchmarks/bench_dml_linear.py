"""DML-IL against BC and C2L* on ground truth: the LQR gain error on random Linear systems.

For each ``system_seed`` in ``--systems`` (default 0..9; ``make_env("Linear", system_seed=s)`` draws a new
``(A, B)`` and so a new LQR expert ``a = -K s``): collect ``--num-trajectories`` x ``--max-steps``
demonstrations under ``duration``-TCN confounding (the recipes' Linear regime by default: Laplace, scale 0.5,
d = 3), train every method with a linear policy (H = 1) and the true lag ``k = d - 1``, and record
``|K_hat - K|_F / |K|_F`` (:func:`c2l_rl.training.methods.linear_gain_error`).

Methods: ``bc`` and ``c2l_star`` through :func:`c2l_rl.training.methods.train_policy` with the recipes'
settings (``recipes/config/c2l.yaml``); DML-IL through :func:`c2l_rl.training.dml.train_dml_il` with linear
nuisances (the true model class here; 1000 AdamW steps, lr 1e-2 decayed to 0), 5 folds per trajectory,
``K_mix = 5``, and BC's policy budget (3000 Adam steps, batch 256) at lr 1e-2 decayed linearly to 0 (lr 3e-3
left the weak-instrument directions unconverged on systems 1 and 3; chosen on systems 0, 1, 3, 7 before this
run), in four variants:

* ``dml_il``: the DML-IV score ``|g(z) - mean_m pi(h~)|^2``, U-statistic over ``M = 8`` histories;
* ``dml_il_m1``: the same score with the papers' estimator, one history and the plain square;
* ``dml_il_deepiv``: the cross-fitted DeepIV loss ``|a - mean_m pi(h~)|^2`` (``M = 8``, U-statistic);
* ``dml_il_orthogonal``: the orthogonal (one-step corrected) score of :class:`~c2l_rl.objectives.dml.DMLIVLoss`.

Prints a paired table (per method: mean error, wins and mean error reduction with a 95% percentile bootstrap
CI over systems, against BC and against C2L*) and writes one JSON row per (system, method) to
``benchmarks/results/dml_linear.jsonl``.

Usage::

    nice -n 5 python benchmarks/bench_dml_linear.py                    # systems 0..9, ~15 CPU-min, 1 thread
    python benchmarks/bench_dml_linear.py --systems 0 1 --methods bc dml_il
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch

from c2l_rl import collect_demonstrations, load_expert, make_env
from c2l_rl.aggregate import mean_std, paired_difference
from c2l_rl.provenance import BENCHMARK_CODE, code_version
from c2l_rl.training.dml import train_dml_il
from c2l_rl.training.methods import linear_gain_error, train_policy

RESULTS = Path(__file__).resolve().parent / "results" / "dml_linear.jsonl"

#: BC and C2L* exactly as recipes/config/c2l.yaml trains them (linear actor and discriminator).
RECIPE_CFG = {
    "actor": {"hidden_sizes": []},
    "discriminator": {"hidden_sizes": []},
    "train": {"steps": 3000, "batch_size": 256, "lr": 3e-3, "weight_decay": 0.0, "log_every": 500},
    "minimax": {"lr": 3e-3, "betas": [0.0, 0.99], "lr_schedule": "linear", "bc_coeff": 0.0,
                "discriminator_penalty": 0.0},
}
DML_NUISANCE = {"hidden_sizes": [], "steps": 1000, "lr": 1e-2, "batch_size": 256}
DML_VARIANTS = {
    "dml_il": {"score": "dml", "num_samples": 8, "unbiased": True},
    "dml_il_m1": {"score": "dml", "num_samples": 1, "unbiased": False},
    "dml_il_deepiv": {"score": "deepiv", "num_samples": 8, "unbiased": True},
    "dml_il_orthogonal": {"score": "orthogonal", "num_samples": 8, "unbiased": True},
}
METHODS = ("bc", "c2l_star", *DML_VARIANTS)


def dml_cfg(variant: str) -> dict:
    train = dict(RECIPE_CFG["train"], lr=1e-2, lr_schedule="linear")
    dml = dict(DML_VARIANTS[variant], folds=5, mixture_components=5, history=1, nuisance=DML_NUISANCE)
    return {"actor": RECIPE_CFG["actor"], "train": train, "dml": dml}


def run_system(system: int, args) -> list[dict]:
    confounding = {"duration": args.duration, "distribution": args.distribution, "scale": args.scale}
    lag = args.duration - 1
    n, horizon = args.num_trajectories, args.max_steps
    env = make_env("Linear", system_seed=system, batch_size=[n], max_steps=horizon)
    gain = env.base_env.expert_gain
    data_seed = args.data_seed + system
    data = collect_demonstrations(env, load_expert("Linear", system_seed=system), n, max_steps=horizon,
                                  seed=data_seed, frames_per_batch=n * horizon, confounding=confounding)
    rows = []
    for method in args.methods:
        start = time.perf_counter()
        if method in DML_VARIANTS:
            actor, log = train_dml_il(data, lag=lag, cfg=dml_cfg(method), seed=args.seed, progress=False)
            extra = {"outcome_rel_mse": log.history["nuisance_outcome_rel_mse"][0]}
        else:
            actor, _ = train_policy(method, data, lag=lag, env_name="Linear", cfg=RECIPE_CFG, seed=args.seed,
                                    env_kwargs={"system_seed": system}, progress=False)
            extra = {}
        rows.append({
            "system_seed": system, "data_seed": data_seed, "train_seed": args.seed, "method": method,
            "gain_error": linear_gain_error(actor, gain), "seconds": round(time.perf_counter() - start, 2),
            "lag": lag, "num_trajectories": n, "max_steps": horizon, "confounding": confounding, **extra,
            "code": code_version(BENCHMARK_CODE),
        })
    return rows


def paired_table(rows: list[dict], methods: list[str]) -> str:
    by = {(r["method"], r["system_seed"]): r["gain_error"] for r in rows}
    systems = sorted({r["system_seed"] for r in rows})
    lines = [f"gain error |K_hat - K|_F / |K|_F over {len(systems)} Linear systems (seeds {systems[0]}..{systems[-1]})",
             f"{'method':<19}{'mean ± std':>16}   {'vs BC: wins  reduction [95% CI]':<38}{'vs C2L*: wins  reduction [95% CI]'}"]
    for method in methods:
        errors = [by[method, s] for s in systems]
        mean, std = mean_std(errors)
        cells = []
        for ref in ("bc", "c2l_star"):
            if ref not in methods or ref == method:
                cells.append(f"{'-':<38}")
                continue
            d = paired_difference([by[ref, s] for s in systems], errors, seed=0)  # ref - method: > 0 = better
            cells.append(f"{d.wins:>2}/{d.num_pairs:<3}{d.mean:+.3f} [{d.ci_low:+.3f}, {d.ci_high:+.3f}]".ljust(38))
        lines.append(f"{method:<19}{mean:>7.3f} ± {std:<6.3f}   {cells[0]}{cells[1]}")
    lines.append("reduction = mean over systems of (reference error - method error); wins = systems where the method's "
                 "error is lower.")
    return "\n".join(lines)


def write_rows(rows: list[dict], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        for row in rows:
            f.write(json.dumps(row) + "\n")
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--systems", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--num-trajectories", type=int, default=20)
    parser.add_argument("--max-steps", type=int, default=200)
    parser.add_argument("--duration", type=int, default=3)
    parser.add_argument("--distribution", default="laplace")
    parser.add_argument("--scale", type=float, default=0.5)
    parser.add_argument("--data-seed", type=int, default=1000, help="dataset seed = data_seed + system_seed")
    parser.add_argument("--seed", type=int, default=0, help="training seed of every method")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    if len(args.systems) < 2:
        parser.error("a paired comparison needs at least 2 systems")
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", message="The name target_actor_network_params")
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    rows = []
    for system in args.systems:
        rows += run_system(system, args)
        done = {r["method"]: round(r["gain_error"], 3) for r in rows if r["system_seed"] == system}
        print(f"system {system}: {done}", flush=True)
        write_rows(rows, args.out)
    print(paired_table(rows, list(args.methods)))
    print(f"rows: {args.out}")


if __name__ == "__main__":
    sys.exit(main())
