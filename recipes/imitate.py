"""Trains one of BC, DoubIL, ResiduIL, C2L, C2L* on confounded demonstrations and evaluates it.

Usage::

    python recipes/imitate.py --method c2l_star                       # fresh Linear dataset, Stage I lag
    python recipes/imitate.py --method doubil --env LunarLanderContinuous --num-trajectories 30 --scale 0.1 \
        --set actor.hidden_sizes=[256,256]
    python recipes/collect_demos.py --out data/ll && python recipes/imitate.py --data data/ll --method c2l

Config: ``recipes/config/imitate.yaml`` (inherits ``c2l.yaml``). With ``--data`` the env and
confounding settings are read from the dataset's metadata.
"""
from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from utils import linear_gain_error, load_config, method_lag, run_stage1, train_policy  # noqa: E402

from torchrl.record.loggers.csv import CSVLogger  # noqa: E402

from c2l_rl import collect_demonstrations, evaluate_policy, load_demonstrations, load_expert  # noqa: E402
from c2l_rl.data.demonstrations import format_summary, load_demonstration_metadata, summarize_demonstrations  # noqa: E402


def load_or_collect(cfg: dict):
    """The demonstrations: a saved dataset (``--data``) or a fresh confounded collection."""
    if cfg["data"] is not None:
        meta = load_demonstration_metadata(cfg["data"])
        cfg["env"] = meta.get("env", cfg["env"])
        cfg["env_kwargs"] = meta.get("env_kwargs", cfg["env_kwargs"]) or {}
        for key in ("duration", "distribution", "scale"):
            cfg[key] = meta.get("confounding", {}).get(key, cfg[key])
        return load_demonstrations(cfg["data"])
    expert = load_expert(cfg["env"], **cfg["env_kwargs"])
    env = cfg["env"] if not cfg["env_kwargs"] else (lambda: __import__("c2l_rl").make_env(cfg["env"], **cfg["env_kwargs"]))
    confounding = {"duration": cfg["duration"], "distribution": cfg["distribution"], "scale": cfg["scale"]}
    return collect_demonstrations(env, expert, cfg["num_trajectories"], max_steps=cfg["max_steps"], seed=cfg["seed"],
                                  num_envs=cfg["num_envs"], confounding=confounding, progress=cfg["progress"])


def main(argv: list[str] | None = None) -> dict:
    cfg = load_config("imitate", argv, description=__doc__.splitlines()[0])
    torch.set_num_threads(cfg["threads"])
    data = load_or_collect(cfg)
    env_name, env_kwargs, seed, method = cfg["env"], dict(cfg["env_kwargs"] or {}), cfg["seed"], cfg["method"]
    print(format_summary(summarize_demonstrations(data)))

    lag = cfg["lag"]
    if lag is None and method in ("c2l", "c2l_star"):
        search, _ = run_stage1(data, cfg, env_name, seed)
        print(search)
        lag = search.lag
    logger = CSVLogger(exp_name=f"{env_name}_{method}_seed{seed}", log_dir=cfg["logger_dir"])
    actor, log = train_policy(method, data, lag=lag, env_name=env_name, cfg=cfg, seed=seed, env_kwargs=env_kwargs,
                              logger=logger, progress=cfg["progress"])
    expert = load_expert(env_name, **env_kwargs)
    confounding = {"duration": cfg["duration"], "distribution": cfg["distribution"], "scale": cfg["scale"]}
    result = evaluate_policy(actor, env_name, expert=expert, episodes=cfg["eval_episodes"], seed=cfg["eval_seed"],
                             confounding=confounding, env_kwargs=env_kwargs, max_steps=cfg["eval_max_steps"])
    used_lag = None if method == "bc" else method_lag(method, lag)
    print(f"\n{method} (lag {used_lag}) trained {cfg['train']['steps']} steps in {log.seconds:.1f} s")
    print(result)
    metrics = result.as_dict()
    if env_name == "Linear":
        metrics["gain_error"] = linear_gain_error(actor, expert.module.gain)
        print(f"relative gain error |K_hat - K| / |K| = {metrics['gain_error']:.4f}")
    for key, value in metrics.items():
        if isinstance(value, float):
            logger.log_scalar(f"eval/{key}", value)
    if cfg["save_policy"]:
        Path(cfg["save_policy"]).parent.mkdir(parents=True, exist_ok=True)
        torch.save(actor.state_dict(), cfg["save_policy"])
    return {"lag": lag, "metrics": metrics}


if __name__ == "__main__":
    main()
