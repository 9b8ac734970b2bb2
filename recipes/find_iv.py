"""Stage I: finds the instrument lag of a demonstration dataset with the AB criterion.

Usage::

    python recipes/find_iv.py                                  # a fresh confounded Linear dataset (d = 3)
    python recipes/find_iv.py --set generate.duration=5 --set generate.distribution=laplace
    python recipes/find_iv.py --data data/demos/LunarLanderContinuous_d3_normal_n20_s0 --regression nonlinear
    python recipes/find_iv.py --plot none                      # table only

Prints the per-lag table of ``c2l_rl.find_valid_iv`` (p-values, HSIC and moment statistics,
decisions) and writes a PNG plot of p-value against lag (log scale, with the level). Defaults
come from ``recipes/config/find_iv.yaml``.
"""
from __future__ import annotations

import math
import sys
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from utils import load_config  # noqa: E402

from c2l_rl import collect_demonstrations, find_valid_iv, load_demonstrations, make_env  # noqa: E402


def generate_linear(cfg: dict, seed: int):
    """Confounded demonstrations of the Linear env's LQR expert (``generate`` section of the config)."""
    n, steps = cfg["num_trajectories"], cfg["max_steps"]
    env = make_env("Linear", batch_size=(n,), max_steps=steps, seed=seed)
    confounding = dict(duration=cfg["duration"], distribution=cfg["distribution"], scale=cfg["scale"])
    return collect_demonstrations(env, env.base_env.expert_policy(), n, max_steps=steps, seed=seed,
                                  confounding=confounding)


def plot_p_values(result, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    floor = 1e-300
    fig, ax = plt.subplots(figsize=(6, 3.5))
    p = [max(v, floor) for v in result.p_values]
    ax.semilogy(result.lags, p, "o-", label="lag p-value")
    for name, attr in (("HSIC", "hsic_p_value"), ("moment", "moment_p_value")):
        values = [getattr(t, attr) for t in result.tests]
        if not all(math.isnan(v) for v in values):
            ax.semilogy(result.lags, [max(v, floor) for v in values], ".:", alpha=0.7, label=name)
    ax.axhline(result.alpha, color="k", linestyle="--", label=f"alpha = {result.alpha:.2g}")
    if result.lag is not None:
        ax.axvline(result.lag, color="tab:green", alpha=0.4, label=f"instrument lag {result.lag}")
    ax.set_xlabel("lag k (candidate instrument s_{t-k})")
    ax.set_ylabel("p-value")
    ax.set_xticks(result.lags)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None):
    cfg = load_config("find_iv", argv, description=__doc__.splitlines()[0])
    torch.set_num_threads(1)
    start = time.perf_counter()
    if cfg["data"]:
        data = load_demonstrations(cfg["data"])
        title = f"{cfg['data']}"
    else:
        gen = cfg["generate"]
        data = generate_linear(gen, cfg["seed"])
        title = (f"Linear, {gen['num_trajectories']} x {gen['max_steps']}, d = {gen['duration']} "
                 f"({gen['distribution']}): valid lag {gen['duration'] - 1}")
    print(f"data: {tuple(data.batch_size)} ({time.perf_counter() - start:.1f} s)")
    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = find_valid_iv(
            data, max_lag=cfg["max_lag"], alpha=cfg["alpha"], regression=cfg["regression"],
            instrument=cfg["instrument"], test=cfg["test"], block_length=cfg["block_length"], seed=cfg["seed"],
        )
    print(result)
    for w in caught:
        print(f"warning: {w.message}")
    print(f"Stage I took {time.perf_counter() - start:.2f} s")
    if cfg["plot"] and str(cfg["plot"]).lower() not in ("none", "null", "false"):
        path = Path(cfg["plot"])
        plot_p_values(result, path, title)
        print(f"plot: {path.resolve()}")
    return result


if __name__ == "__main__":
    main()
