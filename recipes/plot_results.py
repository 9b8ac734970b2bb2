"""Figures and tables of the T1 / T2 sweeps, laid out like the paper's, from the sweeps' JSON rows.

Reads ``<results>/iv/<profile>/<env>/*.json`` (``recipes/sweep_iv.py``) and
``<results>/policy/<profile>/<env>/*.json`` (``recipes/sweep_policy.py``) and writes, one panel per
env:

* ``iv_trajectories_<profile>.png``: identification accuracy (exact ``lag == d-1`` and valid
  ``lag >= d-1``) vs the number of trajectories ``N`` (d = 3, and the 2-TCN case d = 2);
* ``iv_durations_<profile>.png``: accuracy vs the confounding duration ``d`` (N = 50);
* ``iv_distributions_<profile>.png``: accuracy per confounder distribution (N = 50, d = 3);
* ``policy_<setting>_<profile>.png`` (setting = confounded, unconfounded): action MSE (top row)
  and return (bottom row) vs ``N`` per method, mean ± 1 std over seeds as bands;
* ``policy_intro_<profile>.png``: BC / DoubIL / ResiduIL on 2-TCN vs 3-TCN data (the paper's
  introduction figure).

Error bars of accuracies are ±1 binomial standard error ``sqrt(p (1 - p) / n)``. The return
panel shows the normalised return ``(J - J_random) / (J_expert - J_random)`` for the gym envs and
the cost ``-J`` on a log axis for ``Linear`` (whose random-action return is so low that every
policy normalises to ~1, and where an unstable learned gain costs ~1e9). On log axes a band
whose lower edge ``mean - std`` is not positive is drawn down to ``mean / 10``. ``tables=FILE`` also writes
the numbers as Markdown tables: per T2 setting the mean ± std table (:func:`policy_table`), then (``paired: true``, the default) each method
against the baselines ``paired_baselines`` paired by seed: wins, mean difference and a bootstrap interval
(:func:`paired_table`), and the evaluation standard error of the normalised return beside its spread over
seeds (:func:`evaluation_noise_table`), and the C2L paper's claim judged on the confounded rows, pair by pair
(:func:`c2l_claims_table`).

Usage (a Hydra app; config ``recipes/config/plot_results.yaml``)::

    python recipes/plot_results.py profile=quick out=docs/figures tables=outputs/sweeps/tables_quick.md
    python recipes/plot_results.py profile=full mse_key=mse_clean

Means and stds are over seeds (:func:`c2l_rl.aggregate.mean_std`, sample std ``ddof=1``; a cell with one
seed has no std).
"""
from __future__ import annotations

import math
import statistics
import sys
import warnings
from collections import defaultdict
from pathlib import Path

import hydra
import matplotlib

from c2l_rl import _markdown
from c2l_rl.aggregate import PairedDifference, paired_difference
from c2l_rl.aggregate import mean_std as _mean_std

if __package__:  # python -m recipes.plot_results, or imported as recipes.plot_results
    from . import utils
    from .sweep_cells import is_dirty, load_rows
else:  # python recipes/plot_results.py: recipes/ is on sys.path
    import utils
    from sweep_cells import is_dirty, load_rows

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ENV_ORDER = ("LunarLanderContinuous", "HalfCheetahBullet", "AntBullet", "HalfCheetah-v5", "Hopper-v5", "Linear")
METHOD_ORDER = ("bc", "doubil", "residuil", "c2l", "c2l_star", "dml_il", "dml_il_true")
#: T2 settings with a table, in this order (config/sweep/policy/setting/).
POLICY_SETTINGS = ("confounded", "unconfounded", "tcn2", "horizon5", "horizon10", "horizon20")
METHOD_LABELS = {"bc": "BC", "doubil": "DoubIL", "residuil": "ResiduIL", "c2l": "C2L", "c2l_star": "C2L*",
                 "dml_il": "DML-IL", "dml_il_true": "DML-IL (true k)"}
METHOD_COLORS = {"bc": "tab:gray", "doubil": "tab:blue", "residuil": "tab:green", "c2l": "tab:orange",
                 "c2l_star": "tab:red", "dml_il": "tab:purple", "dml_il_true": "tab:brown"}
DISTRIBUTION_ORDER = ("normal", "uniform", "gamma", "exponential", "lognormal", "beta", "laplace", "student_t")
TRAJECTORIES = (10, 20, 30, 40, 50)
#: Action-error metrics the T2 figures can show.
MSE_KEYS = ("mse_confounded", "mse_clean", "trajectory_error_confounded", "trajectory_error_clean")
#: Metrics :func:`paired_table` compares; ``return`` stands for each env's :func:`return_key`.
PAIRED_METRICS = MSE_KEYS + ("return", "J_normalized", "J", "cost", "gain_error")
#: Metrics where a higher value is better (returns); every other metric is an error or a cost.
HIGHER_IS_BETTER = ("J_normalized", "J")
#: Default baselines of the paired tables: every other method is compared with each of them.
PAIRED_BASELINES = ("bc", "doubil")
#: Bootstrap of the paired tables' intervals: fixed, so the same rows always give the same table.
BOOTSTRAP_SEED = 0
NUM_BOOTSTRAP = 10_000


# ----------------------------------------------------------------------------- statistics
def mean_std(values: list[float | None]) -> tuple[float, float]:
    """Mean and sample std (``ddof=1``) of the finite values; std ``nan`` for one value, both for none."""
    return _mean_std(values, ddof=1, drop_missing=True)


def rate(flags: list[bool]) -> tuple[float, float, int]:
    """Proportion, its binomial standard error, and the count."""
    n = len(flags)
    if n == 0:
        return math.nan, math.nan, 0
    p = sum(bool(f) for f in flags) / n
    return p, math.sqrt(p * (1 - p) / n), n


# ----------------------------------------------------------------------------- loading
def load_sweep(results: Path, sweep: str, profile: str, *, include_dirty: bool = False,
               envs=None) -> dict[str, list[dict]]:
    """``{env: rows}`` of one sweep and profile; warns when an env mixes settings.

    Rows computed from uncommitted code (``code`` ending in ``+dirty``) are left out unless
    ``include_dirty``; ``envs`` (names) keeps only those envs.
    """
    by_env = defaultdict(list)
    dirty = 0
    for row in load_rows(Path(results) / sweep / profile):
        if envs is not None and row["env"] not in envs:
            continue
        if is_dirty(row) and not include_dirty:
            dirty += 1
            continue
        by_env[row["env"]].append(row)
    if dirty:
        print(f"{sweep}/{profile}: left out {dirty} rows computed from uncommitted code (+dirty)", file=sys.stderr)
    for env, rows in by_env.items():
        by_group = defaultdict(set)  # T2 settings (their noise) and methods (their sections) differ by design
        for r in rows:
            by_group[(r.get("setting", ""), r.get("method", ""))].add(r["settings_hash"])
        for group, hashes in by_group.items():
            if len(hashes) > 1:
                where = f"{sweep}/{profile}/{env}" + "".join(f" {k}={v}" for k, v in zip(("setting", "method"), group) if v)
                warnings.warn(f"{where}: rows from {len(hashes)} different settings are mixed ({sorted(hashes)}), "
                              "e.g. a retrained expert or a changed option; re-run the sweep or use a separate tag.",
                              stacklevel=2)
    return dict(by_env)


def ordered_envs(envs) -> list[str]:
    return [e for e in ENV_ORDER if e in envs] + sorted(e for e in envs if e not in ENV_ORDER)


def confounder_weights(row: dict) -> str:
    """A T1 row's k-TCN coefficients: ``ones`` (rows from before the field existed) or ``normalized``."""
    return row.get("confounder_weights", "ones")


def iv_cells(rows: list[dict], *, duration=None, distribution=None, num_trajectories=None,
             weights: str = "ones") -> dict:
    """Rows of T1 with the confounder ``weights`` grouped by cell coordinates ``(d, distribution, N)`` after filtering."""
    cells = defaultdict(list)
    for r in rows:
        if confounder_weights(r) != weights:
            continue
        if duration is not None and r["duration"] != duration:
            continue
        if distribution is not None and r["distribution"] != distribution:
            continue
        if num_trajectories is not None and r["num_trajectories"] != num_trajectories:
            continue
        cells[(r["duration"], r["distribution"], r["num_trajectories"])].append(r)
    return cells


# ----------------------------------------------------------------------------- T1 figures
def _panels(n: int, *, rows: int = 1, width: float = 3.6, height: float = 3.0):
    fig, axes = plt.subplots(rows, n, figsize=(max(width * n, 6.0), height * rows), squeeze=False)
    return fig, axes


def _accuracy_line(ax, xs, groups, *, label_prefix="", style="-", color_exact="tab:red", color_valid="tab:blue"):
    for key, color, name in (("exact", color_exact, "exact (k = d-1)"), ("valid", color_valid, "valid (k ≥ d-1)")):
        stats = [rate([r[key] for r in g]) for g in groups]
        ys = [s[0] for s in stats]
        es = [s[1] for s in stats]
        ax.errorbar(xs, ys, yerr=es, fmt=style + "o", color=color, capsize=3, ms=4,
                    label=f"{label_prefix}{name}")


def plot_iv_trajectories(by_env: dict, out: Path) -> Path | None:
    envs = ordered_envs(by_env)
    if not envs:
        return None
    fig, axes = _panels(len(envs))
    for ax, env in zip(axes[0], envs):
        for d, style, prefix in ((3, "-", "d=3 "), (2, "--", "d=2 ")):
            cells = iv_cells(by_env[env], duration=d, distribution="normal")
            ns = sorted({n for (_, _, n) in cells})
            if ns:
                _accuracy_line(ax, ns, [cells[(d, "normal", n)] for n in ns], label_prefix=prefix, style=style,
                               color_exact="tab:red" if d == 3 else "salmon",
                               color_valid="tab:blue" if d == 3 else "lightsteelblue")
        _finish_accuracy(ax, env, "trajectories N")
    axes[0][0].legend(fontsize=7, loc="lower right")
    fig.suptitle("T1: IV identification accuracy vs N (Gaussian confounders)", fontsize=10)
    return _save(fig, out)


def plot_iv_durations(by_env: dict, out: Path) -> Path | None:
    envs = [e for e in ordered_envs(by_env)
            if any(d >= 4 for (d, _, _) in iv_cells(by_env[e], distribution="normal", num_trajectories=50))]
    if not envs:
        return None
    fig, axes = _panels(len(envs))
    for ax, env in zip(axes[0], envs):
        cells = iv_cells(by_env[env], distribution="normal", num_trajectories=50)
        ds = sorted({d for (d, _, _) in cells if d >= 3})
        if ds:
            _accuracy_line(ax, ds, [cells[(d, "normal", 50)] for d in ds])
        _finish_accuracy(ax, env, "confounding duration d")
    axes[0][0].legend(fontsize=7, loc="lower right")
    fig.suptitle("T1: IV identification accuracy vs d (N = 50, Gaussian confounders)", fontsize=10)
    return _save(fig, out)


def plot_iv_distributions(by_env: dict, out: Path) -> Path | None:
    envs = [e for e in ordered_envs(by_env)
            if any(d != "normal" for (_, d, _) in iv_cells(by_env[e], duration=3, num_trajectories=50))]
    if not envs:
        return None
    fig, axes = _panels(len(envs), width=4.2)
    for ax, env in zip(axes[0], envs):
        cells = iv_cells(by_env[env], duration=3, num_trajectories=50)
        dists = [d for d in DISTRIBUTION_ORDER if (3, d, 50) in cells]
        xs = range(len(dists))
        for offset, key, color, name in ((-0.2, "exact", "tab:red", "exact"), (0.2, "valid", "tab:blue", "valid")):
            stats = [rate([r[key] for r in cells[(3, d, 50)]]) for d in dists]
            ax.bar([x + offset for x in xs], [s[0] for s in stats], width=0.4, yerr=[s[1] for s in stats],
                   color=color, alpha=0.8, capsize=2, label=name)
        ax.set_xticks(list(xs))
        ax.set_xticklabels(dists, rotation=45, ha="right", fontsize=7)
        _finish_accuracy(ax, env, "")
    axes[0][0].legend(fontsize=7, loc="lower right")
    fig.suptitle("T1: IV identification accuracy per confounder distribution (N = 50, d = 3)", fontsize=10)
    return _save(fig, out)


def _finish_accuracy(ax, env, xlabel):
    ax.set_title(env, fontsize=9)
    ax.set_ylim(-0.03, 1.05)
    ax.axhline(0.8, color="k", lw=0.6, ls=":")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("accuracy")
    ax.grid(alpha=0.3)


# ----------------------------------------------------------------------------- T2 figures
def return_key(env: str) -> str:
    """The return metric plotted for ``env`` (see the module docstring)."""
    return "cost" if env == "Linear" else "J_normalized"


def metric_value(row: dict, metric: str):
    """A row's metric; ``cost`` is ``-J`` (the Linear env's reward is a negative quadratic cost)."""
    if metric == "cost":
        return None if row.get("J") is None else -row["J"]
    return row.get(metric)


def policy_curves(rows: list[dict], setting: str, method: str, metric: str):
    """``(Ns, means, stds, counts, failures)`` of one method's metric vs N (``status == ok`` rows)."""
    by_n, failures = defaultdict(list), 0
    for r in rows:
        if r["setting"] != setting or r["method"] != method:
            continue
        if r.get("status") != "ok":
            failures += 1
            continue
        by_n[r["num_trajectories"]].append(metric_value(r, metric))
    ns = sorted(by_n)
    stats = [mean_std(by_n[n]) for n in ns]
    return ns, [s[0] for s in stats], [s[1] for s in stats], [len(by_n[n]) for n in ns], failures


def _band(ax, ns, means, stds, *, color, label, style="-", log=False):
    ax.plot(ns, means, style, marker="o", ms=3, color=color, label=label)
    lo = [m - s if not log or m - s > 0 else m / 10 for m, s in zip(means, stds)]  # a log axis cannot show <= 0
    hi = [m + s for m, s in zip(means, stds)]
    ax.fill_between(ns, lo, hi, color=color, alpha=0.15, lw=0)


def plot_policy(by_env: dict, setting: str, out: Path, *, mse_key: str, methods=METHOD_ORDER,
                compare_setting: str | None = None) -> Path | None:
    """Two rows (MSE, return) × one column per env; ``compare_setting`` adds its curves dashed."""
    envs = [e for e in ordered_envs(by_env) if any(r["setting"] == setting for r in by_env[e])]
    if not envs:
        return None
    fig, axes = _panels(len(envs), rows=2, width=3.8, height=3.0)
    styles = [(setting, "-", "")]
    if compare_setting:
        styles = [(setting, "-", " (d=2)"), (compare_setting, "--", " (d=3)")]
    for col, env in enumerate(envs):
        rows = by_env[env]
        for metric_row, metric in enumerate((mse_key, return_key(env))):
            ax = axes[metric_row][col]
            for name, style, suffix in styles:
                for method in methods:
                    ns, means, stds, _, failures = policy_curves(rows, name, method, metric)
                    if not ns:
                        continue
                    label = METHOD_LABELS[method] + suffix + (f" ({failures} failed)" if failures else "")
                    _band(ax, ns, means, stds, color=METHOD_COLORS[method], label=label, style=style,
                          log=metric_row == 0 or metric == "cost")
            ax.set_xlabel("trajectories N")
            ax.grid(alpha=0.3)
            if metric_row == 0:
                ax.set_title(env, fontsize=9)
                ax.set_yscale("log")
                ax.set_ylabel("action MSE vs expert" + (" (demo-noise states)" if "confounded" in mse_key else " (clean states)"),
                              fontsize=8)
            elif metric == "cost":
                ax.set_yscale("log")
                ax.set_ylabel("cost −J (log)", fontsize=8)
            else:
                ax.set_ylabel("normalised return J", fontsize=8)
            ax.legend(fontsize=6)
    title = {"confounded": "T2: confounded demonstrations (d = 3)",
             "unconfounded": "T2: unconfounded demonstrations (no confounder)",
             "tcn2": "Introduction figure: 2-TCN (solid) vs 3-TCN (dashed) demonstrations"}.get(setting, setting)
    fig.suptitle(title + "\nmean ± 1 std over seeds", fontsize=10)
    return _save(fig, out)


def _save(fig, out: Path) -> Path:
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


# ----------------------------------------------------------------------------- tables
def iv_cell_order(key: tuple) -> tuple:
    """Sort key of a T1 cell ``(d, distribution, N)``: by d, then the distributions' table order, then N."""
    d, distribution, n = key
    return d, DISTRIBUTION_ORDER.index(distribution) if distribution in DISTRIBUTION_ORDER else 99, n


def iv_table(by_env: dict, *, weights: str = "ones") -> str:
    """Markdown: exact / valid accuracy per cell (d, distribution, N), one column pair per env; only the
    rows whose confounder has the k-TCN coefficients ``weights`` (empty string when there are none).

    Where an env's rows record Stage I's placebo check (``calibrated``), a third column gives the share of
    datasets it flagged (``calibrated`` false: the test's p-values are not to be trusted there).

    Examples:
        >>> row = lambda lag, calibrated: dict(env="A", duration=3, distribution="normal", num_trajectories=50,
        ...                                    exact=lag == 2, valid=lag >= 2, calibrated=calibrated)
        >>> print(iv_table({"A": [row(2, True), row(1, False)]}))
        | d | distribution | N | A exact | A valid | A flagged |
        |---|---|---|---|---|---|
        | 3 | normal | 50 | 50% (2) | 50% (2) | 50% (2) |
    """
    by_env = {e: [r for r in rows if confounder_weights(r) == weights] for e, rows in by_env.items()}
    by_env = {e: rows for e, rows in by_env.items() if rows}
    if not by_env:
        return ""
    envs = ordered_envs(by_env)
    flags = {e: ("exact", "valid") + (("flagged",) if any("calibrated" in r for r in by_env[e]) else ())
             for e in envs}
    keys = sorted({(r["duration"], r["distribution"], r["num_trajectories"]) for e in envs for r in by_env[e]},
                  key=iv_cell_order)
    head = "| d | distribution | N | " + " | ".join(f"{e} {flag}" for e in envs for flag in flags[e]) + " |"
    lines = [head, "|" + "---|" * (3 + sum(len(f) for f in flags.values()))]
    for key in keys:
        cells = []
        for env in envs:
            group = iv_cells(by_env[env], weights=weights).get(key, [])
            for flag in flags[env]:
                values = [r.get("calibrated") is False for r in group] if flag == "flagged" else [r[flag] for r in group]
                p, _, n = rate(values)
                cells.append("–" if n == 0 else f"{p:.0%} ({n})")
        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def iv_comparison_table(by_env: dict, other_by_env: dict, *, label: str, other_label: str) -> str:
    """Markdown: exact / valid accuracy of two T1 sweeps side by side, per (env, d, distribution, N).

    Made for Stage I's default against another option on the same datasets (e.g. the paper's
    single-state instrument, ``instrument=state tag=_state``); only cells both sweeps hold are shown.

    Examples:
        >>> row = lambda exact, rep: dict(env="A", duration=3, distribution="normal", num_trajectories=50,
        ...                               exact=exact, valid=True, rep=rep)
        >>> print(iv_comparison_table({"A": [row(True, 0), row(True, 1)]}, {"A": [row(False, 0), row(True, 1)]},
        ...                           label="default", other_label="state"))
        | env | d | distribution | N | default exact | default valid | state exact | state valid |
        |---|---|---|---|---|---|---|---|
        | A | 3 | normal | 50 | 100% (2) | 100% (2) | 50% (2) | 100% (2) |
    """
    lines = [f"| env | d | distribution | N | {label} exact | {label} valid | {other_label} exact | {other_label} valid |",
             "|" + "---|" * 8]
    for env in ordered_envs(set(by_env) & set(other_by_env)):
        mine, theirs = iv_cells(by_env[env]), iv_cells(other_by_env[env])
        for key in sorted(set(mine) & set(theirs), key=iv_cell_order):
            cells = []
            for group in (mine[key], theirs[key]):
                for flag in ("exact", "valid"):
                    p, _, n = rate([r[flag] for r in group])
                    cells.append(f"{p:.0%} ({n})")
            lines.append(f"| {env} | {key[0]} | {key[1]} | {key[2]} | " + " | ".join(cells) + " |")
    return "\n".join(lines) if len(lines) > 2 else ""


def policy_table(by_env: dict, setting: str, *, mse_key: str) -> str:
    """Markdown: mean ± std of MSE and return per (env, method, N); Linear adds the gain error."""
    lines = []
    for env in ordered_envs(by_env):
        rows = [r for r in by_env[env] if r["setting"] == setting]
        if not rows:
            continue
        ns = sorted({r["num_trajectories"] for r in rows})
        metrics = [mse_key, return_key(env)] + (["gain_error"] if any("gain_error" in r for r in rows) else [])
        for metric in metrics:
            lines += [f"\n**{env}, {setting}: `{metric}`**, mean ± std over the seeds that ran (failed runs: diverged or no instrument)\n",
                      "| method | " + " | ".join(f"N={n}" for n in ns) + " |", "|---|" + "---|" * len(ns)]
            for method in METHOD_ORDER:
                if not any(r["method"] == method for r in rows):
                    continue
                cells = []
                for n in ns:
                    group = [r for r in rows if r["method"] == method and r["num_trajectories"] == n]
                    ok = [r for r in group if r.get("status") == "ok"]
                    mean, std = mean_std([metric_value(r, metric) for r in ok])
                    failed = len(group) - len(ok)
                    if math.isnan(mean):
                        text = "–"
                    else:
                        text = f"{mean:.3g} ± {std:.2g}" if math.isfinite(std) else f"{mean:.3g} (1 seed)"
                    cells.append(text + (f" ({failed} failed)" if failed else ""))
                lines.append(f"| {METHOD_LABELS[method]} | " + " | ".join(cells) + " |")
        lags = []
        for n in ns:
            found = sorted({(r["seed"], r.get("stage1_lag")) for r in rows
                            if r["num_trajectories"] == n and "stage1_lag" in r})
            counts = defaultdict(int)
            for _, lag in found:
                counts[lag] += 1
            lags.append(", ".join(f"k={k}: {c}" for k, c in sorted(counts.items(), key=lambda kv: str(kv[0]))) or "–")
        if any(x != "–" for x in lags):
            users = " / ".join(METHOD_LABELS.get(m, m) for m in _methods(r for r in rows if "stage1_lag" in r))
            lines += ["", f"Stage I lag used by {users} (seeds): " + "; ".join(f"N={n}: {x}" for n, x in zip(ns, lags))]
    return "\n".join(lines)


def _methods(rows) -> list[str]:
    """The methods of ``METHOD_ORDER`` that have at least one of ``rows`` (any status), in that order."""
    found = {r["method"] for r in rows}
    return [m for m in METHOD_ORDER if m in found]


def _format(value: float) -> str:
    """A number with 3 significant digits (ASCII minus, so the tables parse back), ``–`` for nan."""
    return "–" if not math.isfinite(value) else f"{value:.3g}"


def ok_values(rows: list[dict], metric: str) -> dict[tuple[str, int], dict[int, float]]:
    """``{(method, N): {seed: value}}`` of the ``status == ok`` rows whose ``metric`` is a finite number.

    Raises:
        ValueError: two ok rows share (method, N, seed), e.g. rows of two sweeps copied into one folder.
    """
    values = defaultdict(dict)
    for r in rows:
        value = metric_value(r, metric) if r.get("status") == "ok" else None
        if value is None or not math.isfinite(float(value)):
            continue
        cell = values[(r["method"], r["num_trajectories"])]
        if r["seed"] in cell:
            raise ValueError(f"{r['env']} {r['setting']} {r['method']} N={r['num_trajectories']}: two ok rows "
                             f"for seed {r['seed']} ({r.get('_path', '?')}); keep one row per seed.")
        cell[r["seed"]] = float(value)
    return dict(values)


def paired_comparison(a: dict[int, float], b: dict[int, float], *, seed: int = BOOTSTRAP_SEED,
                      num_bootstrap: int = NUM_BOOTSTRAP, confidence: float = 0.95) -> PairedDifference | None:
    """:func:`c2l_rl.aggregate.paired_difference` of ``a - b`` over the seeds both ``{seed: value}`` hold.

    Unlike ``paired_difference`` it takes one pair (the difference itself; no std, no interval) and gives
    ``None`` for no common seed, so a table can show cells where a method failed on most seeds.
    """
    seeds = sorted(set(a) & set(b))
    if len(seeds) >= 2:
        return paired_difference([a[s] for s in seeds], [b[s] for s in seeds], seed=seed,
                                 num_bootstrap=num_bootstrap, confidence=confidence)
    if not seeds:
        return None
    diff = a[seeds[0]] - b[seeds[0]]
    return PairedDifference(mean=diff, std=math.nan, ci_low=math.nan, ci_high=math.nan, confidence=confidence,
                            wins=int(diff > 0), ties=int(diff == 0), losses=int(diff < 0), num_pairs=1)


def _check_paired_args(metric: str, baselines) -> tuple[str, ...]:
    if metric not in PAIRED_METRICS:
        raise ValueError(f"metric must be one of {', '.join(PAIRED_METRICS)}, got {metric!r}.")
    if isinstance(baselines, str):
        raise ValueError(f"baselines must be a sequence of method names, got the string {baselines!r}.")
    baselines = tuple(baselines)
    unknown = [b for b in baselines if b not in METHOD_ORDER]
    if unknown or not baselines:
        raise ValueError(f"baselines must be one or more of {', '.join(METHOD_ORDER)}, got {list(baselines)!r}.")
    return baselines


def paired_table(by_env: dict, setting: str, *, metric: str, baselines=PAIRED_BASELINES, seed: int = BOOTSTRAP_SEED,
                 num_bootstrap: int = NUM_BOOTSTRAP, confidence: float = 0.95) -> str:
    """Markdown: each method against each baseline, paired by seed, per (env, N).

    A pair is a seed where both the method and the baseline ran (``status == ok``) and have a finite
    ``metric``; failed seeds drop out of the pair count. Columns: ``wins/pairs`` (a win is a seed where the
    method is better: lower MSE / gain error / cost, higher return; ties are noted), the mean paired
    difference ``method - baseline`` and its percentile bootstrap interval (:func:`paired_comparison`,
    bootstrap seed ``seed``: reproducible). A baseline is not compared with a baseline listed before it
    (``doubil`` vs ``bc`` is shown, its mirror ``bc`` vs ``doubil`` is not).

    Args:
        by_env: ``{env: rows}`` of :func:`load_sweep`.
        setting: the T2 setting (``confounded``, ``unconfounded``, ``tcn2``).
        metric: one of :data:`PAIRED_METRICS`; ``return`` is each env's :func:`return_key`. Envs with no
            value of the metric (``gain_error`` outside ``Linear``) are left out.
        baselines: methods of :data:`METHOD_ORDER` to compare against.

    Raises:
        ValueError: an unknown metric or baseline.
    """
    baselines = _check_paired_args(metric, baselines)
    lines = []
    for env in ordered_envs(by_env):
        key = return_key(env) if metric == "return" else metric
        rows = [r for r in by_env[env] if r["setting"] == setting]
        values = ok_values(rows, key)
        if not values:
            continue
        methods = _methods(rows)
        bases = [b for b in baselines if b in methods]
        if not bases:
            continue
        higher = key in HIGHER_IS_BETTER
        ns = sorted({r["num_trajectories"] for r in rows})
        better = "higher" if higher else "lower"
        lines += [f"\n**{env}, {setting}: `{key}`, method − baseline paired by seed** ({better} is better; "
                  f"percentile bootstrap CI, {num_bootstrap} resamples, seed {seed})\n",
                  f"| method | baseline | N | wins/pairs | mean difference | {confidence:.0%} CI |",
                  "|---|---|---|---|---|---|"]
        for base in bases:
            for method in methods:
                if method == base or (method in baselines and baselines.index(method) < baselines.index(base)):
                    continue
                for n in ns:
                    if not any(r["method"] == method and r["num_trajectories"] == n for r in rows):
                        continue
                    result = paired_comparison(values.get((method, n), {}), values.get((base, n), {}), seed=seed,
                                               num_bootstrap=num_bootstrap, confidence=confidence)
                    if result is None:
                        wins, mean, ci = "0/0", "–", "–"
                    else:
                        won = result.wins if higher else result.losses
                        ties = f" ({result.ties} tied)" if result.ties else ""
                        wins, mean = f"{won}/{result.num_pairs}{ties}", _format(result.mean)
                        ci = "–" if result.num_pairs < 2 else f"[{_format(result.ci_low)}, {_format(result.ci_high)}]"
                    lines.append(f"| {METHOD_LABELS[method]} | {METHOD_LABELS[base]} | {n} | {wins} | {mean} | {ci} |")
    return "\n".join(lines)


def evaluation_se(row: dict) -> float | None:
    """Standard error of a row's ``J_normalized`` from its evaluation episodes, ``None`` where it lacks the entries.

    ``J_std / sqrt(eval_episodes) / |J_expert - J_random|``: the return's std over the evaluation episodes
    (``J_std``, population std as :func:`c2l_rl.evaluation.evaluate_policy` records it) over the square root
    of their number (``row["settings"]["eval_episodes"]``), in normalised-return units.
    """
    episodes = (row.get("settings") or {}).get("eval_episodes")
    needed = (row.get("J_std"), row.get("J_expert"), row.get("J_random"), episodes)
    if any(v is None for v in needed) or row["J_expert"] == row["J_random"] or episodes < 1:
        return None
    return row["J_std"] / math.sqrt(episodes) / abs(row["J_expert"] - row["J_random"])


def evaluation_noise_table(by_env: dict, setting: str) -> str:
    """Markdown: the std of ``J_normalized`` over seeds beside the mean evaluation standard error, per cell.

    For each (env, method, N) over its ``status == ok`` rows: ``seeds`` (rows with a ``J_normalized``), their
    sample std (:func:`mean_std`), the mean of :func:`evaluation_se` over those rows (``(k of n)`` where only
    k rows record ``J_std``), and whether that SE is below the seed std: ``yes`` means the spread over seeds
    is more than the evaluation episodes' noise, i.e. more evaluation episodes would not tighten the cell.
    """
    lines = []
    for env in ordered_envs(by_env):
        rows = [r for r in by_env[env] if r["setting"] == setting]
        values = ok_values(rows, "J_normalized")
        if not values:
            continue
        lines += [f"\n**{env}, {setting}: evaluation noise of `J_normalized`** (SE = J_std / sqrt(eval_episodes) "
                  "/ |J_expert − J_random| per row, averaged over the seeds)\n",
                  "| method | N | seeds | seed std of J_norm | mean eval SE of J_norm | SE < seed std |",
                  "|---|---|---|---|---|---|"]
        for method in _methods(rows):
            for n in sorted(n for m, n in values if m == method):
                ok = [r for r in rows if r["method"] == method and r["num_trajectories"] == n
                      and r.get("status") == "ok" and r["seed"] in values[(method, n)]]
                _, seed_std = mean_std([r["J_normalized"] for r in ok])
                ses = [se for se in map(evaluation_se, ok) if se is not None]
                se, _ = mean_std(ses)
                se_text = _format(se) + (f" ({len(ses)} of {len(ok)})" if ses and len(ses) < len(ok) else "")
                flag = "–" if math.isnan(se) or math.isnan(seed_std) else ("yes" if se < seed_std else "no")
                lines.append(f"| {METHOD_LABELS[method]} | {n} | {len(ok)} | {_format(seed_std)} | {se_text} "
                             f"| {flag} |")
    return "\n".join(lines)


def training_time_table(by_env: dict, setting: str, *, baseline: str = "bc") -> str:
    """Markdown: per (env, method, N) the median ``train_s`` over the seeds, and the median over seeds of its
    ratio to the ``baseline`` row of the same (N, seed), which ran on the same dataset under the same load.

    ``train_s`` is Stage II alone (C2L's and DoubIL's include their rollouts, not the cached BC policy they
    roll out); Stage I and the evaluation are left out. Rows of every status that trained are counted.
    """
    if baseline not in METHOD_LABELS:
        raise ValueError(f"unknown baseline {baseline!r}; expected one of {sorted(METHOD_LABELS)}")
    lines = []
    for env in ordered_envs(by_env):
        rows = [r for r in by_env[env] if r["setting"] == setting and r.get("train_s") is not None]
        if not rows:
            continue
        seconds = defaultdict(dict)
        for r in rows:
            seconds[(r["method"], r["num_trajectories"])][r["seed"]] = float(r["train_s"])
        ns = sorted({n for _, n in seconds})
        lines += [f"\n**{env}, {setting}: training seconds per row**, median over seeds (× {METHOD_LABELS[baseline]}: "
                  f"median ratio to the {METHOD_LABELS[baseline]} row of the same N and seed)\n",
                  "| method | " + " | ".join(f"N={n}" for n in ns) + " |", "|---|" + "---|" * len(ns)]
        for method in _methods(rows):
            cells = []
            for n in ns:
                own = seconds.get((method, n), {})
                if not own:
                    cells.append("–")
                    continue
                median = statistics.median(own.values())
                text = f"{median:.0f}" if median >= 100 else f"{median:.3g}"
                base = seconds.get((baseline, n), {})
                ratios = [own[s] / base[s] for s in sorted(set(own) & set(base)) if base[s] > 0]
                if method != baseline and ratios:
                    text += f" (×{statistics.median(ratios):.2g})"
                cells.append(text)
            lines.append(f"| {METHOD_LABELS[method]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def wall_times(by_env: dict) -> str:
    lines = []
    for env in ordered_envs(by_env):
        rows = by_env[env]
        total = sum(r.get("wall_s", 0.0) for r in rows)
        lines.append(f"- {env}: {len(rows)} cells, {total / 60:.1f} job-minutes (sum of per-cell wall times)")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- main
#: Methods DML-IL is compared with in :func:`dml_il_claims_table` (its paper's competitors, plus C2L*).
DML_IL_RIVALS = ("bc", "residuil", "c2l_star")


def _wins(method: dict[int, float], rival: dict[int, float], higher_is_better: bool) -> tuple[int, int]:
    """``(wins, pairs)`` of ``method`` against ``rival`` over their common seeds; a tie is not a win."""
    seeds = sorted(set(method) & set(rival))
    sign = 1 if higher_is_better else -1
    return sum(sign * (method[s] - rival[s]) > 0 for s in seeds), len(seeds)


def _better_count(method: dict[int, float], rival: dict[int, float], higher_is_better: bool) -> str:
    """``wins/pairs`` of ``method`` against ``rival`` over their common seeds (``–`` without one)."""
    wins, pairs = _wins(method, rival, higher_is_better)
    return f"{wins}/{pairs}" if pairs else "–"


def dml_il_claims_table(by_env: dict, *, mse_key: str) -> str:
    """Markdown: the DML-IL paper's claim "DML-IL is best in every env" checked on the rows.

    One line per (env, setting, metric) that has ``dml_il`` rows, at the largest ``N`` they reach: DML-IL's
    mean over its ok seeds, the method with the best mean among all but the oracle ``dml_il_true``,
    DML-IL's rank among them, and its paired wins (per seed) against :data:`DML_IL_RIVALS`. The
    horizon settings show whether its margin shrinks as the horizon grows. Empty without ``dml_il`` rows.
    """
    head = ("| env | setting | N | metric | DML-IL | best method (mean) | DML-IL rank | "
            + " | ".join(f"wins vs {METHOD_LABELS[m]}" for m in DML_IL_RIVALS) + " |")
    lines = [head, "|" + "---|" * (7 + len(DML_IL_RIVALS))]
    for env in ordered_envs(by_env):
        for setting in POLICY_SETTINGS:
            rows = [r for r in by_env[env] if r["setting"] == setting]
            ns = sorted({r["num_trajectories"] for r in rows if r["method"] == "dml_il"})
            if not ns:
                continue
            n = ns[-1]
            extra = ("gain_error",) if any("gain_error" in r for r in rows) else ()
            for metric in (mse_key, return_key(env), *extra):
                higher = metric in HIGHER_IS_BETTER
                values = {m: v for (m, size), v in ok_values(rows, metric).items() if size == n}
                if "dml_il" not in values:
                    continue
                means = {m: sum(v.values()) / len(v) for m, v in values.items() if v and m != "dml_il_true"}
                ranked = sorted(means, key=lambda m: -means[m] if higher else means[m])
                best = ranked[0]
                wins = [_better_count(values["dml_il"], values.get(r, {}), higher) for r in DML_IL_RIVALS]
                lines.append(f"| {env} | {setting} | {n} | `{metric}` | {_format(means['dml_il'])} | "
                             f"{METHOD_LABELS[best]} ({_format(means[best])}) | "
                             f"{ranked.index('dml_il') + 1} of {len(ranked)} | " + " | ".join(wins) + " |")
    return "\n".join(lines) if len(lines) > 2 else ""


#: The C2L paper's claim checked by :func:`c2l_claims_table`: its two methods beat each rival on action MSE and
#: return in at least ``CLAIM_MIN_WINS`` of ``CLAIM_PAIRS`` paired seeds, at every N from ``CLAIM_MIN_TRAJECTORIES`` on.
CLAIM_METHODS = ("c2l", "c2l_star")
CLAIM_RIVALS = ("bc", "doubil", "residuil")
CLAIM_MIN_TRAJECTORIES = 30
CLAIM_MIN_WINS, CLAIM_PAIRS = 4, 5


def claim_verdict(wins: int, pairs: int) -> str:
    """``holds``, ``fails`` or ``open`` for ``wins`` of ``pairs`` paired seeds against the 4-of-5 claim.

    ``fails`` as soon as more seeds are lost than the claim allows (2 of the paper's 5), ``holds`` once at
    least 5 pairs are in and 4 in 5 of them are won, ``open`` in between (too few pairs to decide).

    Examples:
        >>> claim_verdict(4, 5), claim_verdict(3, 5), claim_verdict(2, 2), claim_verdict(0, 2)
        ('holds', 'fails', 'open', 'fails')
    """
    if not 0 <= wins <= pairs:
        raise ValueError(f"need 0 <= wins <= pairs, got wins={wins}, pairs={pairs}.")
    if pairs - wins > CLAIM_PAIRS - CLAIM_MIN_WINS:
        return "fails"
    if pairs >= CLAIM_PAIRS and wins * CLAIM_PAIRS >= CLAIM_MIN_WINS * pairs:
        return "holds"
    return "open"


def c2l_claims_table(by_env: dict, *, mse_key: str, setting: str = "confounded") -> str:
    """Markdown: the C2L paper's claim checked on the rows of ``setting``, per (env, N ≥ 30, method, metric).

    The claim (:data:`CLAIM_METHODS` beat each of :data:`CLAIM_RIVALS` on ``mse_key`` and on the env's
    :func:`return_key` in at least 4 of 5 paired seeds from N = 30 on) is judged per comparison by
    :func:`claim_verdict`; a line's verdict is ``fails`` if any comparison fails, ``holds`` if all hold,
    ``open`` otherwise. Ties count as losses. Empty without rows of both a claim method and a rival.
    """
    rivals_head = " | ".join(f"wins vs {METHOD_LABELS[m]}" for m in CLAIM_RIVALS)
    lines = [f"| env | N | method | metric | {rivals_head} | claim |", "|" + "---|" * (5 + len(CLAIM_RIVALS))]
    for env in ordered_envs(by_env):
        rows = [r for r in by_env[env] if r["setting"] == setting and r["num_trajectories"] >= CLAIM_MIN_TRAJECTORIES]
        metrics = {m: ok_values(rows, m) for m in (mse_key, return_key(env))}
        for n in sorted({r["num_trajectories"] for r in rows}):
            for method in CLAIM_METHODS:
                for metric, values in metrics.items():
                    mine = values.get((method, n))
                    if not mine:
                        continue
                    higher = metric in HIGHER_IS_BETTER
                    counts = [_better_count(mine, values.get((rival, n), {}), higher) for rival in CLAIM_RIVALS]
                    verdicts = [claim_verdict(*_wins(mine, values.get((rival, n), {}), higher))
                                for rival in CLAIM_RIVALS]
                    if all(c == "–" for c in counts):
                        continue
                    verdict = ("fails" if "fails" in verdicts else "holds" if set(verdicts) == {"holds"}
                               else "open")
                    lines.append(f"| {env} | {n} | {METHOD_LABELS[method]} | `{metric}` | " + " | ".join(counts)
                                 + f" | {verdict} |")
    return "\n".join(lines) if len(lines) > 2 else ""


def tables_markdown(iv: dict, policy: dict, *, profile: str, mse_key: str, baselines=PAIRED_BASELINES,
                    paired: bool = True) -> str:
    """Every Markdown table of one profile's rows: T1 accuracy, then per T2 setting the mean ± std table,
    the paired comparisons with ``baselines``, the evaluation-noise table and the training times
    (:func:`training_time_table`), then the C2L paper's claim
    (:func:`c2l_claims_table`), DML-IL's (:func:`dml_il_claims_table`) and the cell wall times."""
    parts = []
    if iv:
        parts += ["## T1: identification accuracy, exact / valid (datasets)\n", iv_table(iv), ""]
        long_horizon = iv_table(iv, weights="normalized")
        if long_horizon:
            parts += ["## T1: DML-IL's long-horizon regime (c_j = 1/sqrt(d)), exact / valid (datasets)\n",
                      long_horizon, ""]
        parts += ["Cell wall times:\n", wall_times(iv), ""]
    for setting in POLICY_SETTINGS:
        table = policy_table(policy, setting, mse_key=mse_key)
        if not table:
            continue
        parts += [f"## T2: {setting}\n", table, ""]
        if paired:
            tables = [paired_table(policy, setting, metric=m, baselines=baselines)
                      for m in (mse_key, "return", "gain_error")]
            parts += [f"### T2: {setting}, paired by seed\n", *[t for t in tables if t], ""]
        noise = evaluation_noise_table(policy, setting)
        if noise:
            parts += [f"### T2: {setting}, evaluation noise vs seed spread\n", noise, ""]
        times = training_time_table(policy, setting)
        if times:
            parts += [f"### T2: {setting}, training time\n", times, ""]
    c2l_claims = c2l_claims_table(policy, mse_key=mse_key)
    if c2l_claims:
        parts += [f"## T2: C2L's paper claim (C2L and C2L* beat BC, DoubIL and ResiduIL in ≥ {CLAIM_MIN_WINS} of "
                  f"{CLAIM_PAIRS} paired seeds from N = {CLAIM_MIN_TRAJECTORIES} on), confounded\n", c2l_claims, ""]
    claims = dml_il_claims_table(policy, mse_key=mse_key)
    if claims:
        parts += ["## T2: DML-IL against its paper's claim (best in every env)\n", claims, ""]
    if policy:
        parts += ["Cell wall times:\n", wall_times(policy), ""]
    return "\n".join(parts) + "\n"


def block_name(*, profile: str, envs=None, mse_key: str = "mse_confounded", compare: str | None = None) -> str:
    """The name of a generated block: the options that regenerate it (:func:`block_options` reads them).

    Examples:
        >>> block_name(profile="quick", envs=["HalfCheetah-v5"])
        'profile=quick envs=HalfCheetah-v5 mse_key=mse_confounded'
        >>> block_options(block_name(profile="full"))
        {'profile': 'full', 'envs': None, 'mse_key': 'mse_confounded', 'compare': None}
        >>> block_name(profile="quick", compare="quick_state")
        'profile=quick mse_key=mse_confounded compare=quick_state'
    """
    parts = [f"profile={profile}"] + ([f"envs={','.join(envs)}"] if envs else []) + [f"mse_key={mse_key}"]
    return " ".join(parts + ([f"compare={compare}"] if compare else []))


def block_options(name: str) -> dict:
    """``{"profile", "envs", "mse_key", "compare"}`` from a :func:`block_name`."""
    options = dict(part.split("=", 1) for part in name.split())
    unknown = set(options) - {"profile", "envs", "mse_key", "compare"}
    if "profile" not in options or unknown:
        raise ValueError(f"not a plot_results block name: {name!r}")
    envs = options.get("envs")
    return {"profile": options["profile"], "envs": envs.split(",") if envs else None,
            "mse_key": options.get("mse_key", "mse_confounded"), "compare": options.get("compare")}


def block_markdown(results: Path, options: dict, *, include_dirty: bool = False) -> str:
    """The content of the generated block with :func:`block_options` ``options``, from the rows under ``results``.

    Without ``compare``: every table of the profile (:func:`tables_markdown`). With ``compare`` (another
    T1 results folder, e.g. ``quick_state``): Stage I's default and that sweep side by side
    (:func:`iv_comparison_table`).
    """
    select = {"include_dirty": include_dirty, "envs": options["envs"]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        iv = load_sweep(Path(results), "iv", options["profile"], **select)
        if options.get("compare"):
            other = load_sweep(Path(results), "iv", options["compare"], **select)
            table = iv_comparison_table(iv, other, label=options["profile"], other_label=options["compare"])
            return f"## T1: {options['profile']} against {options['compare']}, exact / valid (datasets)\n\n{table}\n"
        policy = load_sweep(Path(results), "policy", options["profile"], **select)
    if not iv and not policy:
        return ""
    return tables_markdown(iv, policy, profile=options["profile"], mse_key=options["mse_key"])


#: The ``source`` of the blocks this script generates (``<!-- BEGIN plot_results: ... -->``).
BLOCK_SOURCE = "plot_results"


def block_markers(name: str) -> tuple[str, str]:
    """The HTML comments that delimit a generated block ``name`` in a Markdown file."""
    return _markdown.block_markers(name, source=BLOCK_SOURCE)


def read_block(path: Path, name: str) -> str:
    """The text between the markers of block ``name`` in ``path`` (see :func:`splice_block`)."""
    return _markdown.read_block(path, name, source=BLOCK_SOURCE)


def splice_block(path: Path, name: str, content: str) -> None:
    """Replaces the generated block ``name`` of the Markdown file ``path`` with ``content``.

    The rest of the file is kept as it is, so hand-written prose and generated tables can sit side by side, and
    ``tests/test_results_md.py`` can check that the committed tables are what the committed rows give.
    """
    _markdown.splice_block(path, name, content, source=BLOCK_SOURCE)


def run(cfg: dict) -> list[Path]:
    """Draws every figure the rows allow and, with ``tables``, writes the Markdown tables; returns the paths."""
    out = Path(cfg["out"])
    written = []
    select = {"include_dirty": bool(cfg.get("include_dirty", False)), "envs": cfg.get("envs")}
    iv = load_sweep(Path(cfg["results"]), "iv", cfg["profile"], **select)
    policy = load_sweep(Path(cfg["results"]), "policy", cfg["profile"], **select)
    p, mse_key = cfg["profile"], cfg["mse_key"]
    if mse_key not in MSE_KEYS:
        raise ValueError(f"mse_key must be one of {', '.join(MSE_KEYS)}, got {mse_key!r}.")
    baselines = _check_paired_args(mse_key, cfg.get("paired_baselines", PAIRED_BASELINES))
    for path in (
        plot_iv_trajectories(iv, out / f"iv_trajectories_{p}.png"),
        plot_iv_durations(iv, out / f"iv_durations_{p}.png"),
        plot_iv_distributions(iv, out / f"iv_distributions_{p}.png"),
        plot_policy(policy, "confounded", out / f"policy_confounded_{p}.png", mse_key=mse_key),
        plot_policy(policy, "unconfounded", out / f"policy_unconfounded_{p}.png", mse_key=mse_key),
        plot_policy(policy, "tcn2", out / f"policy_intro_{p}.png", mse_key=mse_key,
                    methods=("bc", "doubil", "residuil"), compare_setting="confounded"),
    ):
        if path is not None:
            written.append(path)
            print(f"wrote {path}")
    if cfg["tables"]:
        text = tables_markdown(iv, policy, profile=p, mse_key=mse_key, baselines=baselines,
                               paired=cfg.get("paired", True))
        tables = Path(cfg["tables"])
        tables.parent.mkdir(parents=True, exist_ok=True)
        tables.write_text(f"# Sweep tables (profile {p})\n\n" + text)
        written.append(tables)
        print(f"wrote {tables}")
    if cfg.get("results_md"):
        # the block is what tests/test_results_md.py rebuilds (default baselines)
        block = block_name(profile=p, envs=cfg.get("envs"), mse_key=mse_key, compare=cfg.get("compare"))
        content = block_markdown(Path(cfg["results"]), block_options(block), include_dirty=select["include_dirty"])
        splice_block(Path(cfg["results_md"]), block, content)
        written.append(Path(cfg["results_md"]))
        print(f"updated the block {block!r} of {cfg['results_md']}")
    if not written:
        print(f"no result rows under {cfg['results']}/{{iv,policy}}/{p}", file=sys.stderr)
    return written


@hydra.main(config_path="config", config_name="plot_results", version_base=None)
def main(cfg) -> list[Path]:
    return run(utils.to_dict(cfg))


if __name__ == "__main__":
    main()
