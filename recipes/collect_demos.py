"""Collects a confounded demonstration dataset with an env's expert and saves it (memmap TensorDict).

Usage::

    python recipes/collect_demos.py                                   # small confounded Linear set
    python recipes/collect_demos.py --env LunarLanderContinuous --num-trajectories 50 --duration 3
    python recipes/collect_demos.py --env HalfCheetahBullet --distribution gamma --num-envs 2 --parallel true
    python recipes/collect_demos.py --env LunarLanderContinuous --duration 2 --weights "[0.1, 8.0]" --scale 0.5

Defaults come from ``recipes/config/collect_demos.yaml`` (the per-env confounding scales
live there). The expert is ``c2l_rl.load_expert(env)`` (the LQR controller for ``Linear``).
The summary table printed at the end (returns, clipped fraction, realised noise
autocorrelation) is also written into the dataset's metadata JSON.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from utils import load_config  # noqa: E402

from c2l_rl import ENV_NAMES, load_expert  # noqa: E402
from c2l_rl.data.demonstrations import (  # noqa: E402
    collect_demonstrations,
    format_summary,
    save_demonstrations,
    summarize_demonstrations,
)
from c2l_rl.envs.registry import env_info  # noqa: E402
from c2l_rl.transforms.confounding import ConfoundingNoise  # noqa: E402

REPO_DIR = Path(__file__).resolve().parent.parent


def confounding_from_config(cfg: dict) -> ConfoundingNoise:
    """The ConfoundingNoise the config describes (``scale: null`` → the env's default scale)."""
    scale = cfg["scale"]
    if scale is None:
        scales = cfg.get("default_scales") or {}
        if cfg["env"] not in scales:
            raise SystemExit(f"No default scale for {cfg['env']!r} in collect_demos.yaml; pass --scale.")
        scale = scales[cfg["env"]]
    return ConfoundingNoise(
        cfg["duration"],
        distribution=cfg["distribution"],
        scale=scale,
        weights=cfg["weights"],
        action_noise_scale=cfg["action_noise_scale"],
        shared=cfg["shared"],
        seed=cfg["seed"],
    )


def default_out(cfg: dict) -> Path:
    name = f"{cfg['env']}_d{cfg['duration']}_{cfg['distribution']}_n{cfg['num_trajectories']}_s{cfg['seed']}"
    return REPO_DIR / "data" / "demos" / name


def main(argv: list[str] | None = None) -> Path:
    cfg = load_config("collect_demos", argv, description=__doc__.splitlines()[0])
    torch.set_num_threads(1)
    if cfg["env"] not in ENV_NAMES:
        raise SystemExit(f"Unknown env {cfg['env']!r}; choose one of {', '.join(ENV_NAMES)}.")
    try:
        cn = confounding_from_config(cfg)
    except ValueError as err:
        raise SystemExit(f"Invalid confounding arguments: {err}") from None
    max_steps = cfg["max_steps"] or env_info(cfg["env"]).max_steps
    out = Path(cfg["out"]) if cfg["out"] else default_out(cfg)
    if out.exists() and not cfg["overwrite"]:
        raise SystemExit(f"{out} exists; pass --overwrite true or another --out.")

    print(f"collecting {cfg['num_trajectories']} trajectories of {cfg['env']} (<= {max_steps} steps) with {cn}")
    start = time.perf_counter()
    data = collect_demonstrations(
        cfg["env"],
        load_expert(cfg["env"]),
        cfg["num_trajectories"],
        max_steps=max_steps,
        seed=cfg["seed"],
        num_envs=cfg["num_envs"],
        confounding=cn,
        parallel=cfg["parallel"],
        progress=cfg["progress"],
    )
    seconds = time.perf_counter() - start
    summary = summarize_demonstrations(data)
    print(format_summary(summary))
    steps = summary["num_steps"]
    print(f"{steps} steps in {seconds:.1f} s ({steps / seconds:.0f} steps/s)")
    metadata = {
        "env": cfg["env"],
        "num_trajectories": cfg["num_trajectories"],
        "max_steps": max_steps,
        "seed": cfg["seed"],
        "num_envs": cfg["num_envs"],
        "confounding": cn.config,
        "expert": f"c2l_rl.load_expert({cfg['env']!r})",
        "command": " ".join(["python recipes/collect_demos.py", *(sys.argv[1:] if argv is None else argv)]),
        "summary": summary,
    }
    save_demonstrations(data, out, metadata=metadata, overwrite=cfg["overwrite"])
    print(f"saved to {out}")
    return out


if __name__ == "__main__":
    main()
