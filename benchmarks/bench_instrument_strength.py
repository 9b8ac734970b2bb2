"""How strong each lag's instrument is on the T2 datasets: canonical correlations of ``s_t`` with ``z_k``.

Stage I picks the first valid lag, ``k = d - 1``; DoubIL and ResiduIL use ``k = 1``, invalid for ``d = 3`` but
closer in time to ``s_t``. A later lag predicts ``s_t`` less well, so its IV estimate is noisier. This
benchmark measures by how much, on the very datasets the T2 sweep trains on (``recipes/sweep_policy.py``'s
cell config: ``setting=confounded``, the given profile, the first ``--n`` trajectories of each seed's
dataset, collected under ``data_root`` if missing).

For each (env, seed, lag ``k`` in ``--lags``, instrument) it records
:func:`c2l_rl.instrument_strength` of ``x = s_t`` against ``z = s_{t-k}`` (``state``) or
``(s_{t-k}, a_{t-k-1})`` (``state_action``, Stage I's candidate) over the usable steps: every canonical
correlation, the weakest and the median, and the Cragg–Donald statistic. Nothing here uses an action
label beyond the instrument itself, and no setting of any method is chosen from it.

Usage::

    python benchmarks/bench_instrument_strength.py run --override data_root=/path/to/sweep/data
    python benchmarks/bench_instrument_strength.py run --envs Linear --seeds 0 1 2
    python benchmarks/bench_instrument_strength.py report --results-md RESULTS.md

``run`` appends one JSON row per (env, seed, lag, instrument) to
``benchmarks/results/instrument_strength.jsonl`` and skips those it has for the same settings and commit;
``report`` prints the table and rebuilds the ``bench_instrument_strength`` block of a Markdown file
(``tests/test_results_md.py`` checks it).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # python benchmarks/bench_instrument_strength.py: import the recipes package
    sys.path.insert(0, str(ROOT))

from c2l_rl import instrument_strength  # noqa: E402
from c2l_rl._markdown import report_blocks  # noqa: E402
from c2l_rl.aggregate import mean_std  # noqa: E402
from c2l_rl.provenance import BENCHMARK_CODE, code_version  # noqa: E402
from c2l_rl.training.instruments import INSTRUMENTS, annotate_instrument, instrument_keys  # noqa: E402
from recipes import sweep_cells, sweep_policy, utils  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "instrument_strength.jsonl"
BLOCK_SOURCE = "bench_instrument_strength"
DEFAULT_ENVS = ("HalfCheetahBullet", "AntBullet", "Linear")


def cell_config(env: str, seed: int, num_trajectories: int, profile: str, overrides=()) -> dict:
    """The T2 sweep's resolved config of a confounded cell (``recipes/config/sweep_policy.yaml``).

    Examples:
        >>> cfg = cell_config("Linear", 0, 20, "quick")
        >>> cfg["env"], cfg["duration"], cfg["num_trajectories"], cfg["seed"]
        ('Linear', 3, 20, 0)
    """
    sweep_cells.register_sweep_groups("policy")
    with initialize_config_dir(config_dir=str(utils.CONFIG_DIR), version_base=None):
        cfg = compose("sweep_policy", overrides=[f"env={env}", "setting=confounded", f"profile={profile}",
                                                 f"seed={seed}", f"num_trajectories={num_trajectories}",
                                                 *overrides])
    return sweep_cells.resolve_job_config(cfg)


def lag_rows(data, lags: list[int], duration: int) -> list[dict]:
    """One row per (lag, instrument): the strength of ``z_k`` for ``s_t`` on ``data`` ([N, T] demonstrations)."""
    rows = []
    for lag in lags:
        for instrument in INSTRUMENTS:
            annotated = annotate_instrument(data.clone(), lag, instrument=instrument)
            usable = annotated["iv_mask"] & annotated["collector", "mask"]
            z = torch.cat([annotated[key][usable] for key in instrument_keys(instrument)], -1)
            strength = instrument_strength(annotated["observation"][usable], z)
            rows.append({"lag": lag, "instrument": instrument, "valid": lag >= duration - 1,
                         "weakest": strength.weakest, "median": strength.median,
                         "cragg_donald": strength.cragg_donald,
                         "canonical_correlations": [round(float(r), 6) for r in strength.canonical_correlations],
                         "num_rows": strength.num_rows, "num_regressors": strength.num_regressors,
                         "num_instruments": strength.num_instruments})
    return rows


def read_rows(path: Path = RESULTS) -> list[dict]:
    """The rows of ``path`` (none if it does not exist)."""
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def strength_block(rows: list[dict]) -> str:
    """Markdown: per env and instrument, each lag's weakest and median canonical correlation over the seeds.

    ``mean ± std`` over the seeds; the Cragg–Donald column is the median over the seeds. A later row of the
    same (env, seed, lag, instrument) replaces an earlier one.
    """
    if not rows:
        return ""
    cells: dict[tuple, dict[int, dict]] = {}
    for r in rows:
        cells.setdefault((r["env"], r["instrument"], r["lag"]), {})[r["seed"]] = r
    lines = []
    order = {env: i for i, env in enumerate(DEFAULT_ENVS)}
    for env in sorted({r["env"] for r in rows}, key=lambda e: (order.get(e, len(order)), e)):
        sample = next(r for r in rows if r["env"] == env)
        lines += [f"\n**{env}** (d = {sample['duration']}, N = {sample['num_trajectories']}, "
                  f"{sample['num_regressors']} state dimensions; mean ± std over seeds)\n",
                  "| instrument | lag | valid | seeds | weakest canonical corr. | median canonical corr. | "
                  "Cragg–Donald (median) |",
                  "|---|---|---|---|---|---|---|"]
        for instrument in INSTRUMENTS:
            for lag in sorted({k for (e, i, k) in cells if e == env and i == instrument}):
                by_seed = cells[(env, instrument, lag)]
                weakest = mean_std([r["weakest"] for r in by_seed.values()])
                median = mean_std([r["median"] for r in by_seed.values()])
                cd = statistics.median(r["cragg_donald"] for r in by_seed.values())
                lines.append(f"| {instrument} | {lag} | {'yes' if lag >= sample['duration'] - 1 else 'no'} | "
                             f"{len(by_seed)} | {weakest[0]:.3f} ± {weakest[1]:.3f} | "
                             f"{median[0]:.3f} ± {median[1]:.3f} | {cd:.1f} |")
    return "\n".join(lines).lstrip("\n") + "\n"


#: The RESULTS.md blocks ``report --results-md`` rebuilds (``<!-- BEGIN bench_instrument_strength: name -->``).
RESULTS_MD_BLOCKS = {"strength per lag": strength_block}


def run(args) -> None:
    if min(args.lags) < 1:
        raise SystemExit(f"--lags must be >= 1, got {args.lags}")
    torch.set_num_threads(1)
    code = code_version(BENCHMARK_CODE)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    done = {(r["env"], r["seed"], r["lag"], r["instrument"], r["settings_hash"], r["code"])
            for r in read_rows(args.out)}
    for env in args.envs:
        for seed in args.seeds:
            cfg = cell_config(env, seed, args.n, args.profile, args.override)
            digest = sweep_cells.stable_hash({"dataset": sweep_policy.cell_dataset_spec(cfg).key, "n": args.n})
            lags = [k for k in args.lags
                    if any((env, seed, k, i, digest, code) not in done for i in INSTRUMENTS)]
            if not lags:
                continue
            start = time.perf_counter()
            spec, data, _, _ = sweep_policy.cell_demonstrations(cfg)
            for row in lag_rows(data, lags, int(cfg["duration"])):
                row = {"env": env, "seed": seed, "num_trajectories": args.n, "duration": int(cfg["duration"]),
                       **row, "dataset": spec.key, "settings_hash": digest, "code": code}
                with open(args.out, "a") as f:
                    f.write(json.dumps(row) + "\n")
            print(f"{env} seed {seed}: lags {lags} in {time.perf_counter() - start:.1f} s", flush=True)
    print(strength_block(read_rows(args.out)))


def report(args) -> None:
    report_blocks(read_rows(args.out), RESULTS_MD_BLOCKS, source=BLOCK_SOURCE, results_md=args.results_md)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("mode", choices=("run", "report"))
    parser.add_argument("--envs", nargs="+", default=list(DEFAULT_ENVS))
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(5)))
    parser.add_argument("--n", type=int, default=40, help="the first N trajectories of each seed's dataset")
    parser.add_argument("--lags", type=int, nargs="+", default=[1, 2, 3, 4])
    parser.add_argument("--profile", default="full", help="the T2 sweep profile whose datasets are measured")
    parser.add_argument("--override", nargs="*", default=[], help="Hydra overrides of the sweep's cell config")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--results-md", help="report: rebuild this file's bench_instrument_strength block")
    args = parser.parse_args(argv)
    run(args) if args.mode == "run" else report(args)


if __name__ == "__main__":
    sys.exit(main())
