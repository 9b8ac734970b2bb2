r"""The game's regularisation chosen from demonstrations alone: held-out moment violation per variant (issue 27, 2a).

For each calibration cell (env, setting, N) of the T2 sweep's config (``recipes/config/sweep_policy.yaml``,
profile ``full``, a dataset seed that no reported row uses), C2L\* (lag 2, the valid lag of the 3-TCN
confounding) and ResiduIL (lag 1) are trained once per named variant of the game's options (:data:`VARIANTS`)
on 80% of the trajectories, from the same BC warm start (trained on those trajectories with the env group's
``train.*``). Every ``--eval-every`` steps, and at the end, the game's own held-out monitor
(``minimax.holdout_fraction``, :class:`c2l_rl.training.convergence.MomentViolation`) measures the moment
violation ``E|E[a - pi(s) | z]|^2`` on the 20% held-out trajectories at the method's own lag. Recorded:

* ``violation``: that curve (label-free: demonstrated actions and past states), the criterion;
* ``violation_bc``: the same for the BC warm start (a variant that ends above it made the game worse than BC);
* ``violation_valid``: the final policy's violation at the valid lag 2 (for ResiduIL, whose own lag is invalid);
* ``expert``: ``mean |pi(s_t) - pi_E(s_t)|^2`` against the clean expert on the held-out states. A label:
  reported to diagnose, never used to choose.

The pre-registered rule that turns these rows into a default is in ``benchmarks/results/stage2_diagnosis.md``
(:func:`choose_variant`).

Usage::

    python -m benchmarks.bench_stage2_game run      # HalfCheetahBullet, confounded N = 20 and 50 (~75 min on 2 cores)
    python -m benchmarks.bench_stage2_game report --results-md benchmarks/results/stage2_diagnosis.md

``run`` appends one JSON row per (env, setting, N, seed, method, variant) to
``benchmarks/results/stage2_game.jsonl`` and skips those it has for the same settings and commit.
"""
from __future__ import annotations

import copy
import statistics
import time
from pathlib import Path

import torch

from c2l_rl._io import append_jsonl, read_jsonl
from c2l_rl.experiments.cells import stable_hash
from c2l_rl.experiments.policy import cell_demonstrations
from c2l_rl.provenance import BENCHMARK_CODE, code_version
from c2l_rl.training.convergence import MomentViolation, split_trajectories
from c2l_rl.training.loop import valid_steps
from c2l_rl.training.methods import train_policy

from benchmarks._common import calibration_parser, check_calibration_seeds, report_rows, sweep_cell_config
from benchmarks.bench_stage2_regime import expert_error

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "stage2_game.jsonl"
BLOCK_SOURCE = "bench_stage2_game"
DEFAULT_ENVS = ("HalfCheetahBullet",)
#: The calibration cells: (setting, N). Dataset seed 100 is never a reported seed (those are 0-4).
DEFAULT_CELLS = (("confounded", 20), ("confounded", 50))
#: The game's methods and their lags (the 3-TCN confounding of the ``confounded`` setting: lag 2 is valid).
METHOD_LAGS = {"c2l_star": 2, "residuil": 1}
VALID_LAG = 2
HOLDOUT = 0.2
#: The candidates: overrides of the env group's ``minimax`` section (pre-registered in stage2_diagnosis.md).
VARIANTS = {
    "current": {},
    "actor_only_wd": {"adversary_weight_decay": 0.0},
    "wd_1e-4": {"weight_decay": 1e-4},
    "wd_0": {"weight_decay": 0.0},
    "bc_0.05": {"bc_coeff": 0.05},
    "cold_start": {"warm_start": False},
    "wd_1e-4+bc_0.05": {"weight_decay": 1e-4, "bc_coeff": 0.05},
    "wd_1e-4+bc_0.05+cold": {"weight_decay": 1e-4, "bc_coeff": 0.05, "warm_start": False},
    # the C2L authors' HalfCheetah settings (../shared/REFERENCES.md): OAdam betas (0, 0.01), lr 9e-6, BC term
    # 0.05, no warm start, weight decay 9e-6, 5e4 steps of batch 128, a constant lr
    "authors": {"betas": [0.0, 0.01], "lr": 9e-6, "bc_coeff": 0.05, "warm_start": False, "weight_decay": 9e-6,
                "steps": 50000, "batch_size": 128, "lr_schedule": "constant"},
}


def variant_config(cfg: dict, variant: str, *, eval_every: int) -> dict:
    """``cfg`` with the variant's ``minimax`` overrides and the held-out monitor on (the last iterate is kept).

    Examples:
        >>> cfg = variant_config({"minimax": {"weight_decay": 5e-3}}, "wd_0", eval_every=1000)
        >>> cfg["minimax"]["weight_decay"], cfg["minimax"]["holdout_fraction"], cfg["minimax"]["select"]
        (0.0, 0.2, 'last')
    """
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}.")
    out = copy.deepcopy(dict(cfg))
    out["minimax"] = {**dict(out.get("minimax") or {}), **VARIANTS[variant], "holdout_fraction": HOLDOUT,
                      "eval_every": int(eval_every), "select": "last", "patience": None}
    return out


def run(args) -> None:
    torch.set_num_threads(args.threads)
    code = code_version(BENCHMARK_CODE)
    done = {(r["env"], r["setting"], r["num_trajectories"], r["seed"], r["method"], r["variant"], r["settings_key"])
            for r in read_jsonl(args.out) if r.get("code") == code}
    for env in args.envs:
        for setting, n in args.cells:
            for seed in args.seeds:
                cfg = sweep_cell_config(env, setting, seed, n, overrides=args.override)
                _, data, _, collect_s = cell_demonstrations(cfg)
                kept, heldout = split_trajectories(data, HOLDOUT, seed=seed)  # the game monitor's own split
                bc = None
                error = expert_error(env, dict(cfg["env_kwargs"]))
                states = valid_steps(heldout, ("collector", "mask")).select("observation")

                @torch.no_grad()
                def expert_mse(policy) -> float:
                    return float(error(policy(states.clone())["action"][None], states["observation"])[0])

                for method in args.methods:
                    for variant in args.variants:
                        vcfg = variant_config(cfg, variant, eval_every=args.eval_every)
                        key = stable_hash({k: dict(vcfg[k]) for k in ("train", "actor", "discriminator",
                                                                                  "minimax")})
                        if (env, setting, n, seed, method, variant, key) in done:
                            print(f"skip {env} {setting} N={n} seed={seed} {method} {variant}")
                            continue
                        if bc is None:
                            bc, _ = train_policy("bc", kept, lag=None, env_name=env, cfg=cfg, seed=seed,
                                                 progress=False)
                        lag = METHOD_LAGS[method]
                        start = time.perf_counter()
                        actor, log = train_policy(method, data, lag=lag, env_name=env, cfg=vcfg, seed=seed,
                                                  bc_policy=bc, progress=False)
                        seconds = time.perf_counter() - start
                        own = MomentViolation(heldout, lag=lag, seed=seed)
                        valid = MomentViolation(heldout, lag=VALID_LAG, seed=seed)
                        expert = expert_mse(actor)
                        row = {"env": env, "setting": setting, "num_trajectories": n, "seed": seed,
                               "method": method, "lag": lag, "variant": variant, "settings_key": key,
                               "minimax": dict(vcfg["minimax"]), "train": dict(vcfg["train"]),
                               "steps": log.history["monitor_step"], "violation": log.history["monitor"],
                               "violation_bc": own(bc), "violation_valid": valid(actor),
                               "violation_valid_bc": valid(bc), "expert": expert,
                               "expert_bc": expert_mse(bc),
                               "game_value": log.history.get("game_value", [None])[-1],
                               "collect_s": collect_s, "seconds": seconds, "code": code}
                        append_jsonl(args.out, row)
                        print(f"{env} {setting} N={n} seed={seed} {method} {variant}: violation "
                              f"{row['violation'][-1]:.5f} (BC {row['violation_bc']:.5f}), expert {expert:.3f} "
                              f"(BC {row['expert_bc']:.3f}) ({seconds:.0f} s)", flush=True)


def _excess(row: dict, best: float) -> float:
    """A variant's final violation above its group's lowest, in units of the group's BC warm start's violation.

    The cross-fitted violation can be slightly negative near zero, so a ratio to the lowest is not used.
    """
    scale = row["violation_bc"] if row["violation_bc"] > 0 else 1.0
    return (row["violation"][-1] - best) / scale


def choose_variant(rows) -> str:
    """The pre-registered rule: per (method, cell), each variant's final held-out violation above the group's
    lowest, in units of the group's BC violation; the lowest mean over the methods and cells wins (ties: the
    earlier variant of :data:`VARIANTS`). Only variants run in every group compete.

    Examples:
        >>> rows = [{"method": "c2l_star", "env": "E", "setting": "c", "num_trajectories": 20, "seed": 100,
        ...          "variant": v, "violation": [1.0, x], "violation_bc": 1.5} for v, x in (("current", 2.0),
        ...                                                                               ("wd_0", 1.0))]
        >>> choose_variant(rows)
        'wd_0'
    """
    groups: dict[tuple, dict[str, dict]] = {}
    for row in rows:
        group = (row["method"], row["env"], row["setting"], row["num_trajectories"], row["seed"])
        groups.setdefault(group, {})[row["variant"]] = row
    if not groups:
        raise ValueError("choose_variant needs at least one row.")
    common = set.intersection(*(set(g) for g in groups.values()))
    if not common:
        raise ValueError("No variant was run in every (method, cell) group.")
    scores = {}
    for variant in common:
        scores[variant] = statistics.mean(
            _excess(g[variant], min(g[u]["violation"][-1] for u in common)) for g in groups.values())
    order = list(VARIANTS)
    return min(sorted(common, key=lambda v: order.index(v) if v in order else len(order)), key=scores.get)


def game_table(rows) -> str:
    """Markdown: per method and cell, each variant's final held-out violation, BC's, the label, and the choice."""
    lines = ["Held-out moment violation `E|E[a - pi(s) | z]|^2` (per action dim; label-free, the criterion) at the",
             "method's own lag after the game's step budget, per variant of the game's options; (+x) = its excess",
             "over the group's lowest in units of the BC warm start's violation (the rule's score); `> BC` = it ends",
             "above the BC warm start's (the game made it worse). `valid` =",
             "the violation at the valid lag 2; `expert` = error against the clean expert on the held-out states",
             "(a label, never used to choose).", ""]
    by_env: dict[str, list[dict]] = {}
    for row in rows:
        by_env.setdefault(row["env"], []).append(row)
    for env, env_rows in sorted(by_env.items()):
        cells = sorted({(r["setting"], r["num_trajectories"], r["seed"]) for r in env_rows})
        variants = [v for v in VARIANTS if any(r["variant"] == v for r in env_rows)]
        lines.append(f"**{env}**")
        for method in METHOD_LAGS:
            m_rows = [r for r in env_rows if r["method"] == method]
            if not m_rows:
                continue
            header = " | ".join(f"{s} N={n} seed {seed}" for s, n, seed in cells)
            lines += ["", f"{method} (lag {m_rows[0]['lag']})", "", f"| variant | {header} |",
                      "|---|" + "---|" * len(cells)]
            by_cell = {c: {r["variant"]: r for r in m_rows if (r["setting"], r["num_trajectories"], r["seed"]) == c}
                       for c in cells}
            for variant in variants:
                out = []
                for cell in cells:
                    row = by_cell[cell].get(variant)
                    if row is None:
                        out.append("")
                        continue
                    best = min(r["violation"][-1] for r in by_cell[cell].values())
                    v = row["violation"][-1]
                    flag = " > BC" if v > row["violation_bc"] else ""
                    out.append(f"{v:.4f} (+{_excess(row, best):.2f}){flag}; valid {row['violation_valid']:.4f}; "
                               f"expert {row['expert']:.3f}")
                lines.append(f"| {variant} | " + " | ".join(out) + " |")
            bc_cells = []
            for cell in cells:
                any_row = next(iter(by_cell[cell].values()), None)
                bc_cells.append("" if any_row is None else f"{any_row['violation_bc']:.4f}; valid "
                                f"{any_row['violation_valid_bc']:.4f}; expert {any_row['expert_bc']:.3f}")
            lines.append("| BC warm start | " + " | ".join(bc_cells) + " |")
        chosen = choose_variant(env_rows)
        groups = [r for r in env_rows if r["variant"] == chosen]
        above = sum(r["violation"][-1] > r["violation_bc"] for r in groups)
        verdict = (f"it ends above its BC warm start in {above} of {len(groups)} (method, cell) groups"
                   + (": the game does not converge under any candidate." if 2 * above > len(groups) else "."))
        lines += ["", f"Rule (`choose_variant` over {len(cells)} cells × {len(METHOD_LAGS)} methods): "
                      f"**{chosen}** (`{VARIANTS[chosen] or 'the env group as it is'}`); {verdict} "
                      f"Rows: `{env_rows[0]['code']}`.", ""]
    return "\n".join(lines).rstrip() + "\n"


def _at_fraction(row: dict, fraction: float) -> float:
    """The held-out violation at the first evaluation at or after ``fraction`` of the row's steps."""
    last = row["steps"][-1]
    index = next(i for i, step in enumerate(row["steps"]) if step >= fraction * last)
    return row["violation"][index]


def curve_table(rows) -> str:
    """Markdown (diagnosis 2d, steps to convergence): each variant's held-out violation curve at a quarter, half,
    three quarters and all of its steps, in units of its BC warm start's violation, and its lowest point."""
    lines = ["Held-out moment violation along training (2d: steps to convergence), in units of the BC warm start's",
             "violation (1 = BC's; below 1 = the game improved on BC), at 25 / 50 / 75 / 100% of the variant's",
             "steps; `lowest` = the curve's minimum (same units) and its step. Label-free; diagnosis only.", ""]
    fractions = (0.25, 0.5, 0.75, 1.0)
    for env in sorted({r["env"] for r in rows}):
        lines += [f"**{env}**", "", "| method | cell | variant | 25% | 50% | 75% | 100% | lowest (step) |",
                  "|---|---|---|---|---|---|---|---|"]
        env_rows = [r for r in rows if r["env"] == env]
        order = list(VARIANTS)
        env_rows.sort(key=lambda r: (list(METHOD_LAGS).index(r["method"]), r["num_trajectories"], r["seed"],
                                     order.index(r["variant"]) if r["variant"] in order else len(order)))
        for row in env_rows:
            scale = row["violation_bc"] if row["violation_bc"] > 0 else 1.0
            points = " | ".join(f"{_at_fraction(row, f) / scale:.2f}" for f in fractions)
            low = min(range(len(row["violation"])), key=row["violation"].__getitem__)
            lines.append(f"| {row['method']} | {row['setting']} N={row['num_trajectories']} seed {row['seed']} | "
                         f"{row['variant']} | {points} | {row['violation'][low] / scale:.2f} ({row['steps'][low]}) |")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


#: The generated blocks of stage2_diagnosis.md / RESULTS.md (``tests/test_results_md.py`` checks them).
RESULTS_MD_BLOCKS = {"held-out moment violation per game variant": game_table,
                     "held-out violation curves per game variant": curve_table}


def read_rows(path: Path = RESULTS) -> list[dict]:
    """The committed rows."""
    return read_jsonl(path)


def report(args) -> None:
    report_rows(args.out, RESULTS_MD_BLOCKS, source=BLOCK_SOURCE, targets=args.results_md,
                command="python -m benchmarks.bench_stage2_game run")


def main(argv=None) -> None:
    parser = calibration_parser(__doc__.split("\n")[0], envs=DEFAULT_ENVS, cells=DEFAULT_CELLS, results=RESULTS,
                                threads=1)
    parser.add_argument("--methods", nargs="+", choices=list(METHOD_LAGS), default=list(METHOD_LAGS))
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--eval-every", type=int, default=1000)
    args = parser.parse_args(argv)
    check_calibration_seeds(parser, args)
    {"run": run, "report": report}[args.mode](args)

if __name__ == "__main__":
    main()
