"""Stage I benchmarks: speed of ``find_valid_iv``, its identification accuracy, its type-I error.

Three modes (all seeded, single-threaded per worker):

* ``timing`` (default): ``find_valid_iv`` with ``max_lag = 10`` on ``n`` pairs (1k .. 100k) of a
  state-dim 28, action-dim 8 linear k-TCN system (generated directly, no env overhead), and the
  growth exponent of time in ``n``. Goal: 50k pairs in under 1 s.
* ``accuracy``: the grid of the requirement: the Linear env (LQR expert) with
  ``ConfoundingNoise`` for every ``d`` in 2..7 and non-Gaussian distribution, ``--datasets``
  seeded datasets of ``--num-trajectories`` trajectories collected with
  ``c2l_rl.collect_demonstrations``; Stage I runs on the first ``T`` steps of each trajectory
  for every ``T`` in ``--lengths`` (one collection per seed); prints the *exact*
  (lag == d - 1) and *valid* (lag >= d - 1) rates per ``T``.
* ``calibration``: type-I error at known-valid lags (k = d - 1, d, d + 1 tested on their own),
  for each null (block vs i.i.d.) and test component.

Usage::

    python benchmarks/bench_stage1.py timing
    python benchmarks/bench_stage1.py accuracy --workers 2                  # T = 500, 600, 750, 1000
    python benchmarks/bench_stage1.py accuracy --generator fast --workers 2  # numpy re-simulation, ~10x faster
    python benchmarks/bench_stage1.py calibration --datasets 40
"""
from __future__ import annotations

import argparse
import itertools
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import torch

NON_GAUSSIAN = ("uniform", "gamma", "exponential", "lognormal", "beta", "laplace", "student_t")
DURATIONS = (2, 3, 4, 5, 6, 7)

#: The Linear env and confounding used by the accuracy grid (documented in the report and README).
GRID_ENV = dict(state_dim=3, action_dim=2)  # LinearSystemEnv defaults: noise_scale 0.1 (normal), action_cost 20
GRID_CONFOUNDING = dict(scale=0.5, action_noise_scale=0.0, shared=True)  # weights: all ones


def _one_thread():
    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")


# ------------------------------------------------------------------------------------ data
def linear_env_dataset(duration: int, distribution: str, *, num_trajectories: int, max_steps: int, seed: int,
                       scale: float | None = None):
    """Demonstrations of the Linear env's LQR expert under k-TCN confounding (the real pipeline)."""
    from c2l_rl import collect_demonstrations, make_env

    env = make_env("Linear", batch_size=(num_trajectories,), max_steps=max_steps, seed=seed, **GRID_ENV)
    expert = env.base_env.expert_policy()
    confounding = dict(GRID_CONFOUNDING, duration=duration, distribution=distribution)
    if scale is not None:
        confounding["scale"] = scale
    return collect_demonstrations(env, expert, num_trajectories, max_steps=max_steps, seed=seed,
                                  confounding=confounding)


def fast_linear_dataset(duration: int, distribution: str, *, num_trajectories: int, max_steps: int, seed: int,
                        scale: float | None = None):
    """The same demonstrations as :func:`linear_env_dataset`, simulated directly in numpy (~100x faster).

    Same system (``LinearSystemEnv`` defaults: ``A``, ``B``, LQR gain, ``N(0, 0.1^2)`` state noise,
    ``N(0, 1)`` initial state) and the same ``ConfoundingNoise`` law (``u`` i.i.d., each acting on
    ``d`` consecutive actions with weight 1, pre-episode confounders drawn at reset, shared by the
    action dimensions); only the random streams differ.
    """
    from tensordict import TensorDict

    from c2l_rl.envs.linear import LinearSystemEnv
    from c2l_rl.noise import sample_noise

    env = LinearSystemEnv(**GRID_ENV, seed=0)
    A, B, K = env.A, env.B, env.expert_gain.double().numpy()
    scale = GRID_CONFOUNDING["scale"] if scale is None else scale
    rng = np.random.default_rng(seed)
    N, T = num_trajectories, max_steps
    u = scale * sample_noise(rng, distribution, (N, T + duration - 1, 1))
    s = env.init_scale * rng.standard_normal((N, A.shape[0]))
    obs, act = np.zeros((N, T, A.shape[0])), np.zeros((N, T, B.shape[1]))
    for t in range(T):
        a = -s @ K.T + u[:, t : t + duration].sum(1)
        obs[:, t], act[:, t] = s, a
        s = s @ A.T + a @ B.T + env.noise_scale * rng.standard_normal(s.shape)
    done = torch.zeros(N, T, 1, dtype=torch.bool)
    done[:, -1] = True
    return TensorDict(
        {"observation": torch.tensor(obs, dtype=torch.float32), "action": torch.tensor(act, dtype=torch.float32),
         ("next", "done"): done, ("collector", "mask"): torch.ones(N, T, dtype=torch.bool)},
        batch_size=[N, T],
    )


def synthetic_tcn(n_pairs: int, *, state_dim: int, action_dim: int, duration: int = 3, seed: int = 0,
                  num_trajectories: int = 20, max_lag: int = 10):
    """A fast linear k-TCN dataset ([N, T] TensorDict) with about ``n_pairs`` pairs per lag (timing only)."""
    from tensordict import TensorDict

    from c2l_rl.envs.linear import default_linear_system, lqr_gain

    rng = np.random.default_rng(seed)
    T = math.ceil(n_pairs / num_trajectories) + max_lag + 1
    A, B = default_linear_system(state_dim, action_dim, system_seed=seed)
    K = lqr_gain(A, B, np.eye(state_dim), 20.0 * np.eye(action_dim))
    u = rng.laplace(size=(num_trajectories, T + duration, 1)) / math.sqrt(2)
    s = rng.standard_normal((num_trajectories, state_dim))
    obs = np.zeros((num_trajectories, T, state_dim))
    act = np.zeros((num_trajectories, T, action_dim))
    for t in range(T):
        conf = u[:, t : t + duration].sum(1) * 0.5
        a = -s @ K.T + conf
        obs[:, t], act[:, t] = s, a
        s = s @ A.T + a @ B.T + 0.1 * rng.standard_normal(s.shape)
    return TensorDict(
        {"observation": torch.tensor(obs, dtype=torch.float32), "action": torch.tensor(act, dtype=torch.float32)},
        batch_size=[num_trajectories, T],
    )


# ------------------------------------------------------------------------------------ timing
def reference_seconds(repeats: int = 20) -> float:
    """A fixed workload timed in the same run: 50k x 36 float64 Gram (f64 BLAS) + 50k x 132 float32 Gram."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(50_000, 36, dtype=torch.float64, generator=g)
    b = torch.randn(50_000, 132, generator=g)
    a.T @ a
    t0 = time.perf_counter()
    for _ in range(repeats):
        a.T @ a
        b.T @ b
    return (time.perf_counter() - t0) / repeats


def run_timing(args):
    from c2l_rl.stats.ab_criterion import find_valid_iv

    _one_thread()
    sizes = [int(s) for s in args.sizes]
    ref_before = reference_seconds()
    rows = []
    for n in sizes:
        data = synthetic_tcn(n, state_dim=args.state_dim, action_dim=args.action_dim, seed=0)
        find_valid_iv(data, max_lag=args.max_lag, seed=0)  # warm-up (allocations, BLAS)
        times = []
        for rep in range(args.repeats):
            t0 = time.perf_counter()
            result = find_valid_iv(data, max_lag=args.max_lag, seed=rep)
            times.append(time.perf_counter() - t0)
        rows.append((n, result.num_pairs[0], min(times), float(np.median(times))))
        print(f"n={n:>7}  pairs(lag 1)={result.num_pairs[0]:>7}  best {min(times):7.3f} s  "
              f"median {np.median(times):7.3f} s", flush=True)
    ref = (ref_before + reference_seconds()) / 2
    ns = np.array([r[1] for r in rows], dtype=float)
    ts = np.array([r[2] for r in rows])
    big = ns >= 10_000
    slope = np.polyfit(np.log(ns[big]), np.log(ts[big]), 1)[0] if big.sum() >= 2 else float("nan")
    print(f"\nfind_valid_iv, max_lag={args.max_lag}, state_dim={args.state_dim}, action_dim={args.action_dim}, "
          f"linear 2SLS, HSIC + moment test, 1 thread")
    print(f"reference workload (fixed BLAS job, same run): {ref * 1e3:.1f} ms")
    print(f"{'pairs':>8} {'best s':>8} {'s / 10k pairs':>14} {'x reference':>12}")
    for n, pairs, best, _ in rows:
        print(f"{pairs:>8} {best:>8.3f} {best / pairs * 1e4:>14.4f} {best / ref:>12.1f}")
    print(f"time ~ n^{slope:.2f} for n >= 10k")


# ------------------------------------------------------------------------------------ accuracy
def _accuracy_job(job):
    """One seeded dataset of ``max(lengths)`` steps; Stage I on its first ``T`` steps for every ``T``."""
    duration, distribution, seed, args = job
    _one_thread()
    import warnings

    from c2l_rl.stats.ab_criterion import find_valid_iv

    lengths = sorted(int(t) for t in args.lengths)
    make = linear_env_dataset if args.generator == "env" else fast_linear_dataset
    data = make(duration, distribution, num_trajectories=args.num_trajectories, max_steps=lengths[-1], seed=seed,
                scale=args.scale)
    out = []
    for T in lengths:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = find_valid_iv(data[:, :T].clone(), max_lag=args.max_lag, seed=seed, instrument=args.instrument,
                                   regression=args.regression, test=args.test)
        out.append((T, duration, distribution, seed, result.lag, result.p_values))
    return out


def _pool_map(fn, jobs, workers):
    if workers <= 1:
        return [fn(j) for j in jobs]
    with ProcessPoolExecutor(workers) as pool:
        return list(pool.map(fn, jobs, chunksize=1))


def run_accuracy(args):
    distributions = args.distributions
    durations = [int(d) for d in args.durations]
    jobs = [(d, dist, 1000 * d + s, args) for d, dist in itertools.product(durations, distributions)
            for s in range(args.datasets)]
    t0 = time.time()
    rows = [r for chunk in _pool_map(_accuracy_job, jobs, args.workers) for r in chunk]
    source = ("make_env + ConfoundingNoise + collect_demonstrations" if args.generator == "env"
              else "numpy re-simulation")
    print(f"\nStage I accuracy ({source}): Linear env (LQR expert, {GRID_ENV}), {args.num_trajectories} trajectories, "
          f"ConfoundingNoise {dict(GRID_CONFOUNDING, scale=args.scale or GRID_CONFOUNDING['scale'])}, "
          f"instrument={args.instrument}, regression={args.regression}, test={args.test}, max_lag={args.max_lag}, "
          f"{args.datasets} datasets per cell, default alpha; {time.time() - t0:.0f} s")
    for T in sorted({r[0] for r in rows}):
        exact, valid, worst = {}, {}, {}
        for _, d, dist, seed, lag, p in (r for r in rows if r[0] == T):
            exact.setdefault((d, dist), []).append(lag == d - 1)
            valid.setdefault((d, dist), []).append(lag is not None and lag >= d - 1)
            if d > 2:  # the weakest evidence against an invalid lag: its largest p-value
                worst.setdefault((d, dist), []).append(max(p[: d - 2]))
        print(f"\nT = {T} steps per trajectory: exact rate (lag == d-1) / valid rate (lag >= d-1)")
        print(f"{'d':>3} " + " ".join(f"{dist:>13}" for dist in distributions))
        for d in durations:
            cells = [f"{np.mean(exact[d, dist]):.2f}/{np.mean(valid[d, dist]):.2f}" for dist in distributions]
            print(f"{d:>3} " + " ".join(f"{c:>13}" for c in cells))
        all_exact = np.concatenate([np.array(v, dtype=float) for v in exact.values()])
        min_cell = min(np.mean(v) for v in exact.values())
        print(f"overall exact {all_exact.mean():.3f}; worst cell exact {min_cell:.2f}; "
              f"requirement (every cell >= 0.95) {'MET' if min_cell >= 0.95 else 'not met'}")
        if worst:
            print("median over datasets of the largest p-value at an invalid lag:")
            for d in sorted({k[0] for k in worst}):
                print(f"{d:>3} " + " ".join(f"{np.median(worst[d, dist]):>13.2e}" for dist in distributions))


# ------------------------------------------------------------------------------------ calibration
def _calibration_job(job):
    duration, distribution, seed, args = job
    _one_thread()
    from c2l_rl.stats import ab_criterion as ab

    make = linear_env_dataset if args.generator == "env" else fast_linear_dataset
    data = make(duration, distribution, num_trajectories=args.num_trajectories, max_steps=args.max_steps, seed=seed,
                scale=args.scale)
    out = []
    for null in ("block", "iid"):
        res = ab.find_valid_iv(data, max_lag=duration + 1, seed=seed, hsic={"null": null},
                               instrument=args.instrument, regression=args.regression)
        for t in res.tests[duration - 2:]:  # lags d-1, d, d+1: all valid
            out.append((null, t.lag - (duration - 1), t.p_value, t.hsic_p_value, t.moment_p_value))
    return out


def run_calibration(args):
    durations = [int(d) for d in args.durations]
    jobs = [(d, dist, 5000 + 1000 * d + s, args) for d, dist in itertools.product(durations, args.distributions)
            for s in range(args.datasets)]
    t0 = time.time()
    rows = [r for chunk in _pool_map(_calibration_job, jobs, args.workers) for r in chunk]
    print(f"\nType-I error at valid lags (d-1, d, d+1), d in {durations}, {args.distributions}, "
          f"{args.datasets} datasets each, {args.num_trajectories} x {args.max_steps}; {time.time() - t0:.0f} s")
    print(f"{'null':>6} {'component':>10} {'tests':>6} {'@0.05':>7} {'@0.01':>7} {'@0.001':>7}")
    for null in ("block", "iid"):
        for name, col in (("combined", 2), ("hsic", 3), ("moment", 4)):
            p = np.array([r[col] for r in rows if r[0] == null], dtype=float)
            p = p[~np.isnan(p)]
            if p.size:
                print(f"{null:>6} {name:>10} {p.size:>6} {np.mean(p <= 0.05):>7.3f} {np.mean(p <= 0.01):>7.3f} "
                      f"{np.mean(p <= 0.001):>7.3f}")
    exact = np.array([r[2] for r in rows if r[0] == "block" and r[1] == 0])
    print(f"combined (block null) at the exact valid lag d-1: {np.mean(exact <= 0.01):.3f} at alpha 0.01 "
          f"({exact.size} tests)")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("mode", nargs="?", default="timing", choices=("timing", "accuracy", "calibration"))
    parser.add_argument("--sizes", nargs="+", default=[1000, 3000, 10000, 30000, 50000, 100000])
    parser.add_argument("--state-dim", type=int, default=28)
    parser.add_argument("--action-dim", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--max-lag", type=int, default=None)
    parser.add_argument("--durations", nargs="+", default=list(DURATIONS))
    parser.add_argument("--distributions", nargs="+", default=list(NON_GAUSSIAN))
    parser.add_argument("--datasets", type=int, default=20)
    parser.add_argument("--num-trajectories", type=int, default=20)
    parser.add_argument("--max-steps", type=int, default=1000)
    parser.add_argument("--lengths", nargs="+", default=[500, 600, 750, 1000],
                        help="accuracy: trajectory lengths T evaluated (prefixes of one dataset per seed)")
    parser.add_argument("--scale", type=float, default=None)
    parser.add_argument("--instrument", default="state_action")
    parser.add_argument("--regression", default="linear")
    parser.add_argument("--test", default="auto")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--generator", choices=("env", "fast"), default="env",
                        help="accuracy/calibration data: the real TorchRL pipeline or its numpy re-simulation")
    args = parser.parse_args(argv)
    if args.mode == "timing":
        args.max_lag = args.max_lag or 10
        run_timing(args)
    elif args.mode == "accuracy":
        args.max_lag = args.max_lag or 8
        run_accuracy(args)
    else:
        run_calibration(args)


if __name__ == "__main__":
    sys.exit(main())
