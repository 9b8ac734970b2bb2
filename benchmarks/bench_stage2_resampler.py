r"""The oracle resampler (issue 27, 2c): does C2L's action model or its instrument hold it back?

C2L regresses the demonstrated action on states resampled from ``s_{t-k}``. The library's resampler rolls the
BC policy plus residual blocks of the demonstrations (``resampling.action_model: residual_blocks``); its draws
follow the demonstrations' law only as far as that action model does. The oracle rolls the **confounded expert**
itself (the clean expert plus fresh confounders of the data's own law:
:func:`c2l_rl.noise.confounded_action_noise`, :func:`c2l_rl.resample_from_iv`'s ``action_noise``), so its draws
have the exact conditional law of ``s_t`` given the instrument. Both are trained the same way on their draws
(``train_policy`` on presampled demonstrations: same seed, same actor draw and batches) and evaluated on the T2
sweep's seeded episodes (``c2l_rl.experiments.policy.evaluate_cell``), so each seed pairs. If the oracle closes
C2L's gap to the expert, the action model is what limits it; if not, the instrument is. It uses the expert:
diagnosis only, no default is chosen from it.

Usage::

    python -m benchmarks.bench_stage2_resampler run --override data_root=<data>   # HalfCheetahBullet N = 20, 50
    python -m benchmarks.bench_stage2_resampler report --results-md benchmarks/results/stage2_diagnosis.md

``run`` appends one JSON row per (env, N, seed, method, resampler) to ``benchmarks/results/stage2_resampler.jsonl``
and skips those it has from the same commit.
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from c2l_rl import ConfoundingNoise, IVFinder, load_expert, resample_from_iv
from c2l_rl._io import append_jsonl, read_jsonl
from c2l_rl.envs.rollout import RolloutEnvFactory
from c2l_rl.experiments.policy import bc_policy, cell_dataset_spec, cell_demonstrations, evaluate_cell
from c2l_rl.noise import confounded_action_noise
from c2l_rl.provenance import BENCHMARK_CODE, code_version
from c2l_rl.training.loop import frozen_copy
from c2l_rl.training.methods import train_policy

from benchmarks._common import report_rows, sweep_cell_config

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "stage2_resampler.jsonl"
BLOCK_SOURCE = "bench_stage2_resampler"
#: C2L at the valid lag of the 3-TCN confounding, DoubIL at lag 1 (its own).
METHOD_LAGS = {"c2l": 2, "doubil": 1}
RESAMPLERS = ("library", "oracle")
METRICS = ("mse_clean", "mse_confounded", "J_normalized")


def resampled(cfg: dict, data, path: Path, seed: int, lag: int, resampler: str):
    """The demonstrations with ``S`` draws per usable step from ``resampler``: ``"library"`` (the sweep's own:
    the cell's BC policy and its action model) or ``"oracle"`` (the confounded expert, fresh confounders)."""
    rs = cfg["resampling"]
    annotated = IVFinder(lag=lag)(data.clone())
    factory = RolloutEnvFactory(cfg["env"], cfg["env_kwargs"])
    common = dict(num_samples=rs["num_samples"], seed=seed, batch_size=rs["batch_size"],
                  memory_budget_mb=rs["memory_budget_mb"])
    if resampler == "library":
        policy = frozen_copy(bc_policy(cfg, data, path, seed)).to("cpu")
        return resample_from_iv(factory, policy, annotated, action_model=rs["action_model"],
                                conditional=rs["conditional"], **common)
    if resampler != "oracle":
        raise ValueError(f"resampler must be one of {RESAMPLERS}, got {resampler!r}.")
    expert = load_expert(cfg["env"], **cfg["env_kwargs"])
    law = ConfoundingNoise(**cell_dataset_spec(cfg).confounding).config  # the data's own confounding law
    action_dim = data["action"].shape[-1]
    return resample_from_iv(factory, expert, annotated, action_model="policy", simulator_noise="fresh",
                            action_noise=lambda rollouts, k, s: confounded_action_noise(law, rollouts, k, action_dim,
                                                                                        seed=s), **common)


def run(args) -> None:
    torch.set_num_threads(args.threads)
    code = code_version(BENCHMARK_CODE)
    done = {(r["env"], r["num_trajectories"], r["seed"], r["method"], r["resampler"])
            for r in read_jsonl(args.out) if r.get("code") == code}
    for env in args.envs:
        for n in args.ns:
            for seed in args.seeds:
                cfg = sweep_cell_config(env, "confounded", seed, n, overrides=args.override)
                _, data, path, _ = cell_demonstrations(cfg)
                for method in args.methods:
                    lag = METHOD_LAGS[method]
                    for resampler in args.resamplers:
                        if (env, n, seed, method, resampler) in done:
                            print(f"skip {env} N={n} seed={seed} {method} {resampler}")
                            continue
                        start = time.perf_counter()
                        draws = resampled(cfg, data, path, seed, lag, resampler)
                        resample_s = time.perf_counter() - start
                        actor, _ = train_policy(method, draws, lag=lag, env_name=env, cfg=cfg, seed=seed,
                                                env_kwargs=cfg["env_kwargs"], progress=False)
                        evaluated = evaluate_cell({**cfg, "method": method}, {}, actor, data, path)
                        row = {"env": env, "setting": "confounded", "num_trajectories": n, "seed": seed,
                               "method": method, "lag": lag, "resampler": resampler,
                               **{k: evaluated.get(k) for k in (*METRICS, "status", "eval_seed")},
                               "resample_s": resample_s, "seconds": time.perf_counter() - start, "code": code}
                        append_jsonl(args.out, row)
                        print(f"{env} N={n} seed={seed} {method} {resampler}: mse_clean {row['mse_clean']:.3f}, "
                              f"J_norm {row['J_normalized']:.3f} ({row['seconds']:.0f} s)", flush=True)


def resampler_table(rows) -> str:
    """Markdown: per (env, method, N), each resampler's mean ± std over seeds and the oracle's paired difference."""
    lines = ["C2L / DoubIL trained on the library's resampled states and on the oracle's (the confounded expert",
             "rolled from the instrument with fresh confounders), same seeds, training and evaluation episodes;",
             "mean ± std over seeds; `oracle − library`: mean paired difference and the seeds where the oracle is",
             "better (lower MSE, higher return). Diagnosis: the oracle uses the expert.", "",
             "| env | method (lag) | N | metric | library | oracle | oracle − library | oracle better |",
             "|---|---|---|---|---|---|---|---|"]
    ok = [r for r in rows if r.get("status") == "ok"]
    for env in sorted({r["env"] for r in ok}):
        for method in METHOD_LAGS:
            for n in sorted({r["num_trajectories"] for r in ok if r["env"] == env}):
                cell = {(r["resampler"], r["seed"]): r for r in ok
                        if (r["env"], r["method"], r["num_trajectories"]) == (env, method, n)}
                seeds = sorted({s for (_, s) in cell if ("library", s) in cell and ("oracle", s) in cell})
                if not seeds:
                    continue
                for metric in METRICS:
                    lib = [cell["library", s][metric] for s in seeds]
                    ora = [cell["oracle", s][metric] for s in seeds]
                    diff = [o - b for o, b in zip(ora, lib)]
                    better = sum((d > 0) if metric == "J_normalized" else (d < 0) for d in diff)

                    def fmt(xs):
                        return f"{statistics.mean(xs):.3f} ± {statistics.pstdev(xs):.3f}"

                    lines.append(f"| {env} | {method} ({METHOD_LAGS[method]}) | {n} | `{metric}` | {fmt(lib)} | "
                                 f"{fmt(ora)} | {statistics.mean(diff):+.3f} | {better}/{len(seeds)} |")
    codes = sorted({r["code"] for r in ok})
    return "\n".join(lines + ["", f"Rows: {', '.join(f'`{c}`' for c in codes)}."]) + "\n"


#: The generated blocks of stage2_diagnosis.md (``tests/test_results_md.py`` checks them).
RESULTS_MD_BLOCKS = {"oracle resampler against the library's": resampler_table}


def read_rows(path: Path = RESULTS) -> list[dict]:
    """The committed rows."""
    return read_jsonl(path)


def report(args) -> None:
    report_rows(args.out, RESULTS_MD_BLOCKS, source=BLOCK_SOURCE, targets=args.results_md,
                command="python -m benchmarks.bench_stage2_resampler run")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("mode", choices=("run", "report"))
    parser.add_argument("--envs", nargs="+", default=["HalfCheetahBullet"])
    parser.add_argument("--ns", nargs="+", type=int, default=[20, 50])
    parser.add_argument("--seeds", nargs="+", type=int, default=list(range(5)), help="the reported seeds (a diagnosis)")
    parser.add_argument("--methods", nargs="+", choices=list(METHOD_LAGS), default=["c2l"])
    parser.add_argument("--resamplers", nargs="+", choices=RESAMPLERS, default=list(RESAMPLERS))
    parser.add_argument("--override", nargs="*", default=[], help="Hydra overrides of the sweep's config")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--results-md", nargs="*", type=Path, default=[], help="Markdown files report rebuilds")
    args = parser.parse_args(argv)
    {"run": run, "report": report}[args.mode](args)


if __name__ == "__main__":
    main()
