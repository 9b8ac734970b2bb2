"""Training speed: a K-seed ensemble (``c2l_rl.train_policies``) against K sequential ``train_policy`` runs, and the
loop's overhead over a raw torch loop, all measured in the same run.

Data: HalfCheetahBullet's shapes (26-dim state, 6-dim action) and the env group's networks (2x256 ReLU actor and
adversary), ``N`` trajectories x 1000 steps of synthetic values (timing does not depend on them). For C2L the
simulator's resampling stage (the same for both paths, seed after seed) is replaced by synthetic draws of the
shape it writes, so its row times the training loop only. Per method it reports optimiser steps per second of
one seed (``seed-steps/s``: K x steps / wall time) for both paths and their ratio; ``raw`` is the plain
``nn.Sequential`` + ``Adam`` + ``torch.randint`` batch loop BC would be without torchrl's replay buffer and
loss module, and ``overhead`` is ``train_policy``'s time per step over the raw loop's.

Usage::

    python benchmarks/bench_training.py                  # K = 5, 2000 steps per run, threads 1 and 2
    python benchmarks/bench_training.py --steps 300 --methods bc --threads 1

Rows go to ``benchmarks/results/training.jsonl``; the table is printed.
"""
from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from c2l_rl._io import append_jsonl  # noqa: E402
from c2l_rl.provenance import BENCHMARK_CODE, code_version  # noqa: E402
from c2l_rl.training import ensemble, methods  # noqa: E402
from c2l_rl.training.ensemble import train_policies  # noqa: E402
from c2l_rl.training.methods import train_policy  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "training.jsonl"
OBS_DIM, ACTION_DIM, HORIZON = 26, 6, 1000


def synthetic_demonstrations(num_trajectories: int, seed: int) -> TensorDict:
    """``[N, 1000]`` demonstrations of HalfCheetahBullet's shapes with random values."""
    g = torch.Generator().manual_seed(seed)
    shape = (num_trajectories, HORIZON)
    return TensorDict(observation=torch.randn(*shape, OBS_DIM, generator=g),
                      action=torch.randn(*shape, ACTION_DIM, generator=g),
                      sim_state=torch.zeros(*shape, 1),
                      collector=TensorDict(mask=torch.ones(*shape, dtype=torch.bool), batch_size=shape),
                      batch_size=shape)


def synthetic_resampling(env, policy, data, *, num_samples, seed, **_):
    """Stands in for ``resample_from_iv``: ``num_samples`` synthetic draws per usable step."""
    g = torch.Generator().manual_seed(seed)
    out = data.clone()
    out["resampled_observation"] = torch.randn(*data.shape, num_samples, OBS_DIM, generator=g)
    return out


def raw_bc_seconds_per_step(data: TensorDict, steps: int, batch_size: int, lr: float) -> float:
    """The plain torch loop: a 2x256 MLP, Adam, batches drawn with torch.randint from flat tensors."""
    x, y = data["observation"].reshape(-1, OBS_DIM), data["action"].reshape(-1, ACTION_DIM)
    net = torch.nn.Sequential(torch.nn.Linear(OBS_DIM, 256), torch.nn.ReLU(), torch.nn.Linear(256, 256),
                              torch.nn.ReLU(), torch.nn.Linear(256, ACTION_DIM))
    optimizer = torch.optim.Adam(net.parameters(), lr=lr)
    g = torch.Generator().manual_seed(0)
    start = time.perf_counter()
    for _ in range(steps):
        idx = torch.randint(0, x.shape[0], (batch_size,), generator=g)
        loss = ((net(x[idx]) - y[idx]) ** 2).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return (time.perf_counter() - start) / steps


def method_config(method: str, steps: int) -> dict:
    return {"actor": {"hidden_sizes": [256, 256]}, "discriminator": {"hidden_sizes": [256, 256]},
            "train": {"steps": steps, "lr": 3e-4, "weight_decay": 1e-4, "batch_size": 256},
            "minimax": {"warm_start": False, "discriminator_penalty": 1e-3},
            "resampling": {"num_samples": 2}}


def measure(method: str, datasets: list, seeds: list[int], steps: int) -> dict:
    cfg = method_config(method, steps)
    lag = None if method == "bc" else 2
    start = time.perf_counter()
    for data, seed in zip(datasets, seeds):
        train_policy(method, data, lag=lag, env_name="HalfCheetahBullet", cfg=cfg, seed=seed, progress=False)
    sequential = time.perf_counter() - start
    start = time.perf_counter()
    runs = train_policies(method, datasets, seeds=seeds, lag=lag, env_name="HalfCheetahBullet", cfg=cfg,
                          progress=False)
    together = time.perf_counter() - start
    assert runs.vectorised
    k = len(seeds)
    return {"sequential_s": sequential, "ensemble_s": together, "speedup": sequential / together,
            "sequential_seed_steps_per_s": k * steps / sequential, "ensemble_seed_steps_per_s": k * steps / together}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--trajectories", type=int, default=20)
    parser.add_argument("--methods", nargs="+", default=["bc", "c2l_star", "c2l"])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    methods.resample_from_iv = ensemble.resample_from_iv = synthetic_resampling  # timing the loop only
    seeds = list(range(args.seeds))
    datasets = [synthetic_demonstrations(args.trajectories, s) for s in seeds]
    code = code_version(BENCHMARK_CODE)
    print(f"| threads | method | sequential seed-steps/s | ensemble seed-steps/s | speedup |")
    print("|---|---|---|---|---|")
    for threads in args.threads:
        torch.set_num_threads(threads)
        raw = raw_bc_seconds_per_step(datasets[0], args.steps, 256, 3e-4)
        for method in args.methods:
            row = {"threads": threads, "method": method, "seeds": args.seeds, "steps": args.steps,
                   "trajectories": args.trajectories, **measure(method, datasets, seeds, args.steps),
                   "raw_bc_seconds_per_step": raw, "code": code}
            if method == "bc":
                row["overhead"] = (row["sequential_s"] / (args.seeds * args.steps)) / raw
            row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            append_jsonl(args.out, row)
            extra = f" (train_policy / raw loop: {row['overhead']:.2f}x)" if "overhead" in row else ""
            print(f"| {threads} | {method} | {row['sequential_seed_steps_per_s']:.0f} | "
                  f"{row['ensemble_seed_steps_per_s']:.0f} | {row['speedup']:.2f}x{extra} |", flush=True)


if __name__ == "__main__":
    sys.exit(main())
