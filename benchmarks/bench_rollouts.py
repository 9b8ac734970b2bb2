"""CPU cost of Stage II's simulator rollouts, batched engine against the per-env ``SerialEnv`` path, in one run.

Two measurements per env, each against its baseline measured in the same run (CPU seconds of this
process, ``time.process_time``, so other jobs on the machine matter less):

* **resampling** (C2L / DoubIL): :func:`c2l_rl.resample_from_iv` with ``action_model="policy"`` and
  ``S = 2`` on confounded demonstrations, through :class:`~c2l_rl.envs.rollout.RolloutEnvFactory`
  (copies stepped together in one :class:`~c2l_rl.envs.batched.BatchedSimStateEnv`) and through a
  ``SerialEnv`` of :func:`c2l_rl.make_env` envs of the same batch (the engine before). Rollouts per CPU
  second at lags 1 and 2, for growing numbers of demonstrations (how the cost grows with the data), and
  whether the two paths gave the same draws (they must: same restores, same actions);
* **evaluation**: the seeded episodes of :func:`c2l_rl.evaluate_policy` with the shipped expert, batched
  (``c2l_rl.envs.seeded_episodes.EPISODE_BATCH`` episodes at once) against one episode after another: env steps
  per CPU second; the policy's share of that CPU time (the most that evaluating K policies in one batched pass
  could save); and the batches in ``--workers`` processes against one process (wall-clock steps per second).

Run: ``nice -n 5 python -m benchmarks.bench_rollouts`` (rows appended to
``benchmarks/results/rollouts.jsonl``, the table written to ``benchmarks/results/rollouts.txt``) or
``python -m benchmarks.bench_rollouts --envs LunarLanderContinuous --trajectories 2 --steps 50``
(``--parts workers`` for the worker processes only).
"""
from __future__ import annotations

import argparse
import json
import time
from functools import partial
from pathlib import Path

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import SerialEnv

from c2l_rl import IVFinder, collect_demonstrations, load_expert, make_env, resample_from_iv
from c2l_rl.envs.rollout import RolloutEnvFactory
from c2l_rl.envs.seeded_episodes import EPISODE_BATCH, play_episodes, sequential_episodes
from c2l_rl.provenance import BENCHMARK_CODE, code_version

ENVS = ("LunarLanderContinuous", "HalfCheetahBullet", "AntBullet")
CONFOUNDING = dict(duration=3, distribution="normal", scale=0.2)
RESULTS = Path(__file__).parent / "results"


def resampling_rates(env_name: str, trajectories: int, steps: int, lag: int, batch: int) -> dict:
    """Rollouts per CPU second of both engines on one dataset, and whether their draws agree."""
    expert = load_expert(env_name)
    data = collect_demonstrations(env_name, expert, trajectories, max_steps=steps, seed=0, confounding=CONFOUNDING)
    annotated = IVFinder(lag=lag)(data)
    rollouts = 2 * int(annotated["iv_mask"].sum())
    engines = {
        "batched": RolloutEnvFactory(env_name)(batch),
        "serial": SerialEnv(batch, partial(make_env, env_name)),
    }
    draws, rates = {}, {}
    for name, env in engines.items():
        resample_from_iv(env, expert, annotated[:1, : lag + 2].clone(), seed=0, action_model="policy")  # warm-up
        start = time.process_time()
        out = resample_from_iv(env, expert, annotated.clone(), seed=0, action_model="policy")
        rates[name] = rollouts / (time.process_time() - start)
        draws[name] = out["resampled_observation"]
        env.close()
    return dict(kind="resampling", env=env_name, trajectories=trajectories, steps=steps, lag=lag, batch=batch,
                rollouts=rollouts, batched=rates["batched"], serial=rates["serial"],
                ratio=rates["batched"] / rates["serial"], identical=bool(torch.equal(draws["batched"], draws["serial"])))


def evaluation_rates(env_name: str, episodes: int, steps: int) -> dict:
    """Env steps per CPU second of the batched and the sequential evaluation episodes."""
    expert = load_expert(env_name)
    rates = {}
    for name, run in (("batched", play_episodes), ("sequential", sequential_episodes)):
        start = time.process_time()
        runs = run(env_name, expert, episodes=episodes, seed=0, max_steps=steps)
        rates[name] = sum(r.shape[0] for r in runs) / (time.process_time() - start)
    return dict(kind="evaluation", env=env_name, episodes=episodes, steps=steps, episode_batch=EPISODE_BATCH,
                batched=rates["batched"], sequential=rates["sequential"],
                ratio=rates["batched"] / rates["sequential"])


class _TimedPolicy(TensorDictModuleBase):
    """A policy that adds the CPU seconds of its own calls to ``seconds`` (the rest of an episode is the env's)."""

    def __init__(self, policy):
        super().__init__()
        self.policy, self.seconds = policy, 0.0
        self.in_keys, self.out_keys = policy.in_keys, policy.out_keys

    def forward(self, td):
        start = time.process_time()
        out = self.policy(td)
        self.seconds += time.process_time() - start
        return out


def policy_share(env_name: str, episodes: int, steps: int) -> dict:
    """The share of the batched evaluation's CPU time spent in the policy's calls: what evaluating K policies in one
    batched pass could save at most (the env steps stay K times as many)."""
    policy = _TimedPolicy(load_expert(env_name))
    start = time.process_time()
    play_episodes(env_name, policy, episodes=episodes, seed=0, max_steps=steps)
    total = time.process_time() - start
    return dict(kind="policy_share", env=env_name, episodes=episodes, steps=steps, policy_s=policy.seconds,
                total_s=total, share=policy.seconds / total)


def parallel_evaluation_rates(env_name: str, episodes: int, steps: int, workers: int) -> dict:
    """Env steps per wall-clock second of the batched evaluation episodes in ``workers`` processes against one
    (wall time: the workers' CPU is not this process's), and whether both played the same episodes."""
    expert = load_expert(env_name)
    rates, runs = {}, {}
    for count in (1, workers):
        start = time.perf_counter()
        runs[count] = play_episodes(env_name, expert, episodes=episodes, seed=0, max_steps=steps, workers=count)
        rates[count] = sum(r.shape[0] for r in runs[count]) / (time.perf_counter() - start)
    same = all(torch.allclose(a["observation"], b["observation"], atol=1e-3, rtol=0)
               for a, b in zip(runs[1], runs[workers]))
    return dict(kind="evaluation_workers", env=env_name, episodes=episodes, steps=steps, workers=workers,
                one=rates[1], parallel=rates[workers], ratio=rates[workers] / rates[1], same_episodes=same)


def table(rows: list[dict]) -> str:
    lines = ["resampling: rollouts per CPU second (S = 2, action_model='policy'); ratio = batched / serial",
             f"{'env':24s} {'N x T':>9s} {'lag':>3s} {'batch':>5s} {'rollouts':>8s} {'batched':>8s} {'serial':>8s} "
             f"{'ratio':>6s} identical"]
    for r in rows:
        if r["kind"] == "resampling":
            lines.append(f"{r['env']:24s} {r['trajectories']:>4d}x{r['steps']:<4d} {r['lag']:>3d} {r['batch']:>5d} "
                         f"{r['rollouts']:>8d} {r['batched']:>8.0f} {r['serial']:>8.0f} {r['ratio']:>6.2f} "
                         f"{r['identical']}")
    lines += ["", "evaluation: env steps per CPU second (the shipped expert); ratio = batched / sequential",
              f"{'env':24s} {'episodes':>8s} {'steps':>5s} {'batched':>8s} {'sequential':>10s} {'ratio':>6s}"]
    for r in rows:
        if r["kind"] == "evaluation":
            lines.append(f"{r['env']:24s} {r['episodes']:>8d} {r['steps']:>5d} {r['batched']:>8.0f} "
                         f"{r['sequential']:>10.0f} {r['ratio']:>6.2f}")
    shares = [r for r in rows if r["kind"] == "policy_share"]
    if shares:
        lines += ["", "evaluation: the policy's share of the batched episodes' CPU time (the most a K-policy pass saves)",
                  f"{'env':24s} {'episodes':>8s} {'steps':>5s} {'policy s':>8s} {'total s':>7s} {'share':>6s}"]
        for r in shares:
            lines.append(f"{r['env']:24s} {r['episodes']:>8d} {r['steps']:>5d} {r['policy_s']:>8.2f} "
                         f"{r['total_s']:>7.2f} {r['share']:>6.1%}")
    parallel = [r for r in rows if r["kind"] == "evaluation_workers"]
    if parallel:
        lines += ["", "evaluation in worker processes: env steps per wall-clock second; ratio = workers / one process",
                  f"{'env':24s} {'episodes':>8s} {'steps':>5s} {'workers':>7s} {'one':>6s} {'workers':>7s} "
                  f"{'ratio':>6s} same episodes"]
        for r in parallel:
            lines.append(f"{r['env']:24s} {r['episodes']:>8d} {r['steps']:>5d} {r['workers']:>7d} {r['one']:>6.0f} "
                         f"{r['parallel']:>7.0f} {r['ratio']:>6.2f} {r['same_episodes']}")
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=list(ENVS))
    parser.add_argument("--trajectories", nargs="+", type=int, default=[2, 4, 8],
                        help="demonstrations per resampling run (the data-size axis)")
    parser.add_argument("--steps", type=int, default=100, help="steps per demonstration")
    parser.add_argument("--batch", type=int, default=32, help="copies per rollout env")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--eval-steps", type=int, default=300)
    parts = ["resampling", "evaluation", "policy_share", "workers"]
    parser.add_argument("--parts", nargs="+", choices=parts, default=parts, help="the measurements to run")
    parser.add_argument("--workers", type=int, default=2,
                        help="worker processes of the parallel evaluation (its row: 2 x --episodes episodes)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for env_name in args.envs:
        for lag in (1, 2) if "resampling" in args.parts else ():
            for n in args.trajectories:
                rows.append(resampling_rates(env_name, n, args.steps, lag, args.batch))
                print(table(rows[-1:]).splitlines()[2], flush=True)
        if "evaluation" in args.parts:
            rows.append(evaluation_rates(env_name, args.episodes, args.eval_steps))
            print(table(rows[-1:]).splitlines()[-1], flush=True)
        if "policy_share" in args.parts:
            rows.append(policy_share(env_name, args.episodes, args.eval_steps))
            print(table(rows[-1:]).splitlines()[-1], flush=True)
        if "workers" in args.parts and args.workers > 1:
            rows.append(parallel_evaluation_rates(env_name, args.workers * args.episodes, args.eval_steps,
                                                  args.workers))
            print(table(rows[-1:]).splitlines()[-1], flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "rollouts.jsonl", "a") as f:
        for row in rows:
            f.write(json.dumps(dict(row, date=time.strftime("%Y-%m-%d"), code=code_version(BENCHMARK_CODE))) + "\n")
    every = [json.loads(line) for line in open(args.out / "rollouts.jsonl")]
    latest = {}  # the latest row of each measurement, so that a partial run keeps the others' rows in the table
    for row in every:
        latest[tuple(row.get(k) for k in ("kind", "env", "trajectories", "lag", "episodes", "workers"))] = row
    text = table(list(latest.values()))
    (args.out / "rollouts.txt").write_text(f"# generated by benchmarks/bench_rollouts.py (latest row of each "
                                           f"measurement in rollouts.jsonl, torch threads 1)\n{text}\n")
    print(text)
    return rows


if __name__ == "__main__":
    main()
