"""Evaluates a shipped expert against a uniformly random policy and prints its README table row.

Usage::

    python recipes/evaluate_expert.py --env HalfCheetahBullet --episodes 20 --seed 0
    python recipes/evaluate_expert.py --env HalfCheetahBullet --episodes 20 --seed 0 --write   # update the JSON
    python recipes/evaluate_expert.py --env AntBullet --export --write   # export runs/<env>/best_actor.pt first

Episode ``i`` of both policies runs on ``c2l_rl.make_env(env, seed=seed + i)`` (undiscounted
return, at most ``--max-steps`` steps). ``--write`` stores ``J_expert`` and ``J_random``
(mean, std, returns, seeds) in ``c2l_rl/experts/weights/<env>.json``: the figures used to
normalise returns, ``(J - J_random) / (J_expert - J_random)``.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from expert_utils import (  # noqa: E402
    REPO_DIR,
    atomic_json_save,
    export_expert,
    make_eval_env,
    mean_std,
    run_episodes,
)

from c2l_rl.experts import WEIGHTS_DIR, expert_record, load_expert  # noqa: E402


def evaluate(env_name: str, *, episodes: int, seed: int, max_steps: int, backend: str) -> dict:
    """Expert and random-policy returns over the same seeded episodes."""
    env = make_eval_env(env_name, seed=seed, backend=backend, max_steps=max_steps)
    expert = load_expert(env_name)
    out = {}
    for key, policy in (("J_expert", expert), ("J_random", None)):
        tic = time.perf_counter()
        returns = run_episodes(env, policy, episodes=episodes, seed=seed, max_steps=max_steps)
        mean, std = mean_std(returns)
        out[key] = {
            "mean": mean,
            "std": std,
            "episodes": episodes,
            "seeds": [seed + i for i in range(episodes)],
            "max_steps": max_steps,
            "env": "c2l_rl.make_env" if backend == "make_env" else "torchrl GymEnv",
            "returns": [round(r, 3) for r in returns],
            "eval_time_s": round(time.perf_counter() - tic, 1),
        }
    env.close()
    return out


def table_row(env_name: str, record: dict, result: dict, command: str) -> str:
    """``| env | expert | random | frames | wall time | command |`` (Markdown)."""
    e, r, t = result["J_expert"], result["J_random"], record["training"]
    return (f"| {env_name} | {e['mean']:.1f} ± {e['std']:.1f} | {r['mean']:.1f} ± {r['std']:.1f} "
            f"| {t['frames']:,} | {t['wall_time_s'] / 3600:.2f} h | `{command}` |")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", required=True, help="LunarLanderContinuous, HalfCheetahBullet or AntBullet")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0, help="episode i is seeded seed + i")
    parser.add_argument("--max-steps", type=int, default=1000)
    parser.add_argument("--backend", choices=("make_env", "gym"), default="make_env",
                        help="evaluate on c2l_rl.make_env envs (default) or plain torchrl GymEnv")
    parser.add_argument("--write", action="store_true", help="store J_expert / J_random in the JSON record")
    parser.add_argument("--export", action="store_true",
                        help="first copy runs/<env>/best_actor.pt into c2l_rl/experts/weights")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.max_steps < 1:
        raise SystemExit(f"--episodes and --max-steps must be >= 1, got {args.episodes} and {args.max_steps}.")
    torch.set_num_threads(1)
    if args.export:
        best_path = REPO_DIR / "runs" / args.env / "best_actor.pt"
        if not best_path.exists():
            raise SystemExit(f"--export: no best actor at {best_path}.")
        export_expert(args.env, torch.load(best_path, map_location="cpu", weights_only=False))
    record = expert_record(args.env)
    result = evaluate(args.env, episodes=args.episodes, seed=args.seed, max_steps=args.max_steps,
                      backend=args.backend)
    command = (f"python recipes/train_expert.py --env {args.env} --total-frames {record['training']['frames']}")
    print("| env | expert return | random return | training frames | wall time | command |")
    print("|---|---|---|---|---|---|")
    print(table_row(args.env, record, result, command))
    if args.write:
        weights = WEIGHTS_DIR / f"{args.env}.pt"
        result["J_expert"]["weights_sha256"] = hashlib.sha256(weights.read_bytes()).hexdigest()
        record.update(result)
        record["readme_row"] = table_row(args.env, record, result, command)
        atomic_json_save(record, WEIGHTS_DIR / f"{args.env}.json")
        print(f"wrote J_expert / J_random to {WEIGHTS_DIR / (args.env + '.json')}")
    else:
        print(json.dumps({k: {kk: v[kk] for kk in ("mean", "std")} for k, v in result.items()}))


if __name__ == "__main__":
    main()
