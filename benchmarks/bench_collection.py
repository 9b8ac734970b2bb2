"""Steps/s of demonstration collection, per env, as ratios to baselines measured in the same run.

Timed configurations (random actions everywhere, resets included, the first collector
batch excluded as warm-up):

* ``(i)   gym loop``      plain gymnasium ``env.step`` loop (Linear: the same dynamics in numpy);
* ``(ii)  torchrl``       TorchRL ``GymEnv`` + ``Collector`` (Linear: ``LinearSystemEnv`` alone);
* ``(ii+) make_env``      :func:`c2l_rl.make_env` (sim_state recording, StepCounter, RewardSum) + ``Collector``;
* ``(iii) confounded``    make_env + ConfoundingNoise appended to its Compose (as
  :func:`~c2l_rl.data.demonstrations.collect_demonstrations` builds it) + ``Collector``;
* ``(iii') own layer``    :func:`~c2l_rl.data.demonstrations.make_confounded_env` (the transform on its own
  ``TransformedEnv`` layer, which also records in bare ``env.step``) + ``Collector``;
* ``ParallelEnv x2``      ``TransformedEnv(ParallelEnv(2, make_env), ConfoundingNoise)`` + ``Collector``;
* ``MultiSync x2``        ``MultiSyncCollector`` with 2 workers, each collecting a confounded env.

Single-process rows report CPU time of this process (``time.process_time``), which is
robust to other jobs sharing the machine; multi-process rows only have wall time. Each
number is the best of ``--repeats`` interleaved runs.

Run: ``nice -n 5 python benchmarks/bench_collection.py`` (all envs) or
``python benchmarks/bench_collection.py --envs Linear LunarLanderContinuous --frames 2000``.
"""
from __future__ import annotations

import argparse
import functools
import math
import time
import warnings

import numpy as np
import torch

from c2l_rl import ENV_NAMES, make_env
from c2l_rl.data.demonstrations import make_confounded_env
from c2l_rl.envs.registry import env_info

CONFOUNDING = dict(duration=3, distribution="normal", scale=0.1)
FRAMES_PER_BATCH = 200


# ------------------------------------------------------------------ baselines
class Clock:
    """CPU and wall time together."""

    def __init__(self):
        self.cpu, self.wall = time.process_time(), time.perf_counter()

    def rates(self, steps: int) -> tuple[float, float]:
        return steps / (time.process_time() - self.cpu), steps / (time.perf_counter() - self.wall)


def gym_loop(env_name: str, frames: int) -> tuple[float, float]:
    """(i): steps/s (CPU, wall) of a plain gymnasium loop with random actions."""
    if env_name == "Linear":
        return numpy_linear_loop(frames)
    env = make_gym(env_name)
    env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(200):  # warm-up
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    clock = Clock()
    for _ in range(frames):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    rates = clock.rates(frames)
    env.close()
    return rates


def numpy_linear_loop(frames: int) -> tuple[float, float]:
    """The Linear env's dynamics (with its per-step keyed state noise) as a bare numpy loop."""
    from c2l_rl.envs.linear import LinearSystemEnv
    from c2l_rl.noise import sample_noise

    ref = LinearSystemEnv(seed=0)
    A, B, Q, R = ref.A, ref.B, ref.Q, ref.R
    rng = np.random.default_rng(0)
    s, episode, step = rng.standard_normal(ref.state_dim), 0, 0
    clock = Clock()
    for _ in range(frames):
        a = rng.standard_normal(ref.action_dim)
        _cost = s @ Q @ s + a @ R @ a
        noise = 0.1 * sample_noise(np.random.default_rng([episode, step]), "normal", (ref.state_dim,))
        s = A @ s + B @ a + noise
        step += 1
        if step == 200:
            s, episode, step = rng.standard_normal(ref.state_dim), episode + 1, 0
    return clock.rates(frames)


def make_gym(env_name: str):
    import gymnasium as gym

    info = env_info(env_name)
    if env_name == "LunarLanderContinuous":
        return gym.make(info.gym_id, continuous=True)
    import pybullet_envs_gymnasium  # noqa: F401

    return gym.make(info.gym_id)


def torchrl_baseline(env_name: str):
    """(ii): the plain TorchRL env."""
    if env_name == "Linear":
        from c2l_rl.envs.linear import LinearSystemEnv

        return LinearSystemEnv(seed=0)
    from torchrl.envs import GymEnv

    info = env_info(env_name)
    if env_name == "LunarLanderContinuous":
        return GymEnv(info.gym_id, continuous=True)
    import pybullet_envs_gymnasium  # noqa: F401

    return GymEnv(info.gym_id)


# ------------------------------------------------------------------ collectors
def random_policy(env):
    from torchrl.envs.utils import RandomPolicy

    return RandomPolicy(env.full_action_spec)


def collector_rate(env, frames: int) -> tuple[float, float]:
    from torchrl.collectors import Collector

    collector = Collector(env, random_policy(env), frames_per_batch=FRAMES_PER_BATCH,
                          total_frames=frames + FRAMES_PER_BATCH, auto_register_policy_transforms=False)
    batches = iter(collector)
    next(batches)  # warm-up
    clock, seen = Clock(), 0
    for batch in batches:
        seen += batch.numel()
    rates = clock.rates(seen)
    collector.shutdown()
    return rates


def confounded(env_name: str, seed: int = 0):
    """make_env + ConfoundingNoise in its Compose, as collect_demonstrations builds it."""
    from c2l_rl import ConfoundingNoise

    cn = ConfoundingNoise(**CONFOUNDING, seed=seed)
    cn.__dict__["_warned_composed"] = True  # collectors record through step_and_maybe_reset
    return make_env(env_name, seed=seed).append_transform(cn)


def confounded_own_layer(env_name: str, seed: int = 0):
    return make_confounded_env(env_name, seed=seed, **CONFOUNDING)


def parallel_rate(env_name: str, frames: int) -> float:
    from torchrl.envs import ParallelEnv, TransformedEnv

    from c2l_rl import ConfoundingNoise

    batched = ParallelEnv(2, functools.partial(make_env, env_name))
    env = TransformedEnv(batched, ConfoundingNoise(**CONFOUNDING, seed=0))
    env.set_seed(0)
    try:
        return collector_rate(env, frames)[1]
    finally:
        if not batched.is_closed:
            batched.close()


def multisync_rate(env_name: str, frames: int) -> float:
    from torchrl.collectors import MultiSyncCollector

    factories = [functools.partial(confounded, env_name, seed) for seed in (0, 1)]
    collector = MultiSyncCollector(factories, random_policy(confounded(env_name)),
                                   frames_per_batch=FRAMES_PER_BATCH, total_frames=frames + FRAMES_PER_BATCH,
                                   auto_register_policy_transforms=False)
    batches = iter(collector)
    next(batches)
    start, seen = time.perf_counter(), 0
    for batch in batches:
        seen += batch.numel()
    elapsed = time.perf_counter() - start
    collector.shutdown()
    return seen / elapsed


# ------------------------------------------------------------------ main
def measure(env_name: str, frames: int, repeats: int, batched: bool) -> dict[str, dict[str, float]]:
    """{config: {"cpu": steps/s, "wall": steps/s}}, best of ``repeats`` interleaved runs."""
    cases = {
        "(i) gym loop": lambda: gym_loop(env_name, frames),
        "(ii) torchrl": lambda: collector_rate(torchrl_baseline(env_name), frames),
        "(ii+) make_env": lambda: collector_rate(make_env(env_name, seed=0), frames),
        "(iii) confounded": lambda: collector_rate(confounded(env_name), frames),
        "(iii') own layer": lambda: collector_rate(confounded_own_layer(env_name), frames),
    }
    results = {name: {"cpu": 0.0, "wall": 0.0} for name in cases}
    for _ in range(repeats):
        for name, run in cases.items():
            cpu, wall = run()
            results[name]["cpu"] = max(results[name]["cpu"], cpu)
            results[name]["wall"] = max(results[name]["wall"], wall)
    if batched:
        results["ParallelEnv x2"] = {"cpu": math.nan, "wall": max(parallel_rate(env_name, frames)
                                                                  for _ in range(repeats))}
        results["MultiSync x2"] = {"cpu": math.nan, "wall": max(multisync_rate(env_name, frames)
                                                                for _ in range(repeats))}
    return results


def report(env_name: str, results: dict) -> str:
    gym_rate = results["(i) gym loop"]
    base = results["(ii) torchrl"]
    lines = [f"\n{env_name}", f"{'configuration':20s} {'cpu steps/s':>12s} {'wall steps/s':>13s} "
             f"{'/(ii) cpu':>10s} {'/(i) cpu':>9s} {'/(i) wall':>10s}"]
    for name, r in results.items():
        def ratio(a, b):
            return f"{a / b:.2f}" if math.isfinite(a) and b > 0 else "-"

        lines.append(f"{name:20s} {r['cpu']:12.0f} {r['wall']:13.0f} {ratio(r['cpu'], base['cpu']):>10s} "
                     f"{ratio(r['cpu'], gym_rate['cpu']):>9s} {ratio(r['wall'], gym_rate['wall']):>10s}")
    iii, ii_plus = results["(iii) confounded"], results["(ii+) make_env"]
    lines.append(f"(iii)/(ii) = {iii['cpu'] / base['cpu']:.2f}   (ii)/(i) = {base['cpu'] / gym_rate['cpu']:.2f}   "
                 f"ConfoundingNoise alone (iii)/(ii+) = {iii['cpu'] / ii_plus['cpu']:.2f}   (CPU time)")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=list(ENV_NAMES), choices=ENV_NAMES)
    parser.add_argument("--frames", type=int, default=3000, help="timed steps per configuration")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-batched", action="store_true", help="skip the ParallelEnv / MultiSync rows")
    args = parser.parse_args()
    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    print(f"confounding {CONFOUNDING}, frames/config {args.frames}, best of {args.repeats}, "
          f"collector batch {FRAMES_PER_BATCH}")
    for env_name in args.envs:
        print(report(env_name, measure(env_name, args.frames, args.repeats, not args.no_batched)), flush=True)


if __name__ == "__main__":
    main()
