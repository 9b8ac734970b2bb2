"""Seeded evaluation episodes: episode ``i`` of ``play_episodes(..., seed)`` is the episode of an env seeded ``seed + i``.

:func:`play_episodes` plays them batched (:data:`EPISODE_BATCH` copies of a restorable env in one
:class:`~c2l_rl.envs.batched.BatchedSimStateEnv`), and with ``workers > 1`` runs several such batches at once in
a TorchRL ``ParallelEnv`` (one process per batch, the policy in the calling process): the same clean episodes, on
more cores. Envs without the batched engine play their episodes one after the other.

Examples:
    >>> from c2l_rl.envs.seeded_episodes import play_episodes
    >>> runs = play_episodes("LunarLanderContinuous", None, episodes=2, seed=0, max_steps=5)
    >>> len(runs), runs[0].shape
    (2, torch.Size([5]))
"""
from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Mapping
from functools import partial
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, EnvBase, ParallelEnv, RewardSum, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

from c2l_rl.envs.batched import make_batched_env
from c2l_rl.envs.confounded import make_confounded_env
from c2l_rl.envs.gym import SimStateGymEnv
from c2l_rl.envs.registry import env_info, make_base_env, make_env
from c2l_rl.envs.threads import one_thread
from c2l_rl.transforms.confounding import ConfoundingNoise
from c2l_rl.validation import check_int, check_seed

__all__ = ["EPISODE_BATCH", "play_episodes", "sequential_episodes"]

# Workers are forked where the platform can: a spawned worker imports torch and the package again (about 10 s
# per evaluation on a 2-core machine, against about 1 s to fork); they build their envs after the fork.
_START_METHOD = "fork" if "fork" in multiprocessing.get_all_start_methods() else None

#: Episodes stepped together in one batched env (``BatchedSimStateEnv``): beyond ~16 copies the throughput
#: is flat while each Bullet copy holds ~30 MB.
EPISODE_BATCH = 10


def _batch_env(env_name: str, env_kwargs: dict, count: int, first_seed: int, max_steps: int,
               confounding: dict | None) -> EnvBase:
    """One batch of ``count`` episodes: copy ``i`` seeded ``first_seed + i``, the step limit and return sum, and
    the batch's confounders from one stream seeded ``first_seed`` (what a ``ParallelEnv`` worker builds)."""
    base = make_batched_env(env_name, count, seed=first_seed, **env_kwargs)
    base.seed_copies([first_seed + i for i in range(count)])
    env = TransformedEnv(base, Compose(StepCounter(max_steps), RewardSum()))
    if confounding is not None:
        env = TransformedEnv(env, ConfoundingNoise(**confounding, seed=first_seed), auto_unwrap=False)
    return env


def _bar(total: int, description: str | None) -> tqdm:
    return tqdm(total=total, desc=description, unit="step", disable=description is None, leave=False,
                mininterval=1.0)


def _has_batched_engine(env_name: str, env_kwargs: dict) -> bool:
    """Whether ``env_name`` is a restorable gymnasium env (the batched engine's kind)."""
    probe = make_base_env(env_name, **env_kwargs)
    try:
        return isinstance(probe, SimStateGymEnv)
    finally:
        probe.close()


def _rounds(episodes: int, workers: int) -> list[list[tuple[int, int]]]:
    """The batches ``(first episode, count)`` grouped into rounds of at most ``workers`` batches of one size
    (a ``ParallelEnv``'s workers share one batch size)."""
    batches = [(lo, min(EPISODE_BATCH, episodes - lo)) for lo in range(0, episodes, EPISODE_BATCH)]
    rounds: list[list[tuple[int, int]]] = []
    for batch in batches:
        if rounds and len(rounds[-1]) < workers and rounds[-1][0][1] == batch[1]:
            rounds[-1].append(batch)
        else:
            rounds.append([batch])
    return rounds


def _first_episodes(batch: TensorDictBase) -> list[TensorDictBase]:
    """Each copy's run up to its first end (a batched rollout resets finished copies and goes on)."""
    runs = []
    for row in batch.reshape(-1, batch.shape[-1]).unbind(0):
        done = row["next", "done"].reshape(row.shape[0], -1).any(-1)
        end = int(done.nonzero()[0, 0]) + 1 if bool(done.any()) else row.shape[0]
        runs.append(row[:end])
    return runs


def play_episodes(
    env_name: str,
    policy: Callable[[TensorDictBase], TensorDictBase] | None,
    *,
    episodes: int,
    seed: int,
    max_steps: int | None = None,
    confounding: Mapping[str, Any] | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    workers: int = 1,
    progress: str | None = None,
) -> list[TensorDictBase]:
    """Episode ``i`` starts from the episode of an env seeded ``seed + i`` and runs ``policy`` deterministically.

    Args:
        env_name: a name :func:`c2l_rl.make_env` accepts.
        policy: a TensorDict actor, or ``None`` for uniform random actions.

    Keyword Args:
        episodes: the number of episodes ``>= 1``.
        seed: the first episode's seed ``>= 0``.
        max_steps: the episode limit (default: the env's own).
        confounding: :class:`~c2l_rl.ConfoundingNoise` keyword arguments, or ``None`` for the clean env. The
            confounders of a batch come from one stream seeded by its first episode's seed (one stream per
            episode, seeded ``seed + i``, where episodes run one after the other).
        env_kwargs: passed to :func:`c2l_rl.make_env`.
        workers: batches of :data:`EPISODE_BATCH` episodes played at once, one process each (TorchRL's
            ``ParallelEnv``); 1 plays them in this process. The episodes are the same; the policy's batched
            matmul may round the last bits differently. Random actions (``policy=None``) and confounded episodes
            always run here (their draws come from this process's streams).
        progress: a tqdm bar's description, or ``None`` for no bar.

    Returns:
        one TensorDict per episode, cut at its first ``done``.

    Raises:
        ValueError: for ``episodes < 1``, ``workers < 1``, a negative seed or an unknown env.
    """
    episodes = check_int("episodes", episodes, minimum=1)
    workers = check_int("workers", workers, minimum=1)
    seed = check_seed(seed, allow_none=False)
    info = env_info(env_name)
    max_steps = info.max_steps if max_steps is None else check_int("max_steps", max_steps, minimum=1)
    env_kwargs = dict(env_kwargs or {})
    confounding = None if confounding is None else dict(confounding)
    # building the envs draws from torch's generator: keep it as it was
    with one_thread(), torch.random.fork_rng(devices=[]):
        if not _has_batched_engine(env_name, env_kwargs):
            with _bar(episodes * max_steps, progress) as bar:
                return sequential_episodes(env_name, policy, episodes=episodes, seed=seed, max_steps=max_steps,
                                           confounding=confounding, env_kwargs=env_kwargs, bar=bar)
        rounds = _rounds(episodes, workers if policy is not None and confounding is None else 1)
        runs: list[TensorDictBase] = []
        with _bar(len(rounds) * max_steps, progress) as bar:
            for batches in rounds:
                makers = [partial(_batch_env, env_name, env_kwargs, count, seed + lo, max_steps, confounding)
                          for lo, count in batches]
                env = makers[0]() if len(makers) == 1 else ParallelEnv(len(makers), makers,
                                                                       mp_start_method=_START_METHOD, use_buffers=False)
                try:
                    torch.manual_seed(seed + batches[0][0])
                    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                        batch = env.rollout(max_steps, policy, break_when_any_done=False, break_when_all_done=True,
                                            auto_cast_to_device=False, callback=lambda *_: bar.update(1))
                finally:
                    env.close()
                runs.extend(_first_episodes(batch))
    return runs


def sequential_episodes(env_name: str, policy: Callable | None, *, episodes: int, seed: int, max_steps: int,
                        confounding: dict | None = None, env_kwargs: Mapping[str, Any] | None = None,
                        bar: tqdm | None = None) -> list[TensorDictBase]:
    """The episodes of :func:`play_episodes` one after the other in one env (confounders seeded ``seed + i``)."""
    env_kwargs = dict(env_kwargs or {})
    step_done = None if bar is None else (lambda *_: bar.update(1))
    if confounding is None:
        env = make_env(env_name, max_steps=max_steps, **env_kwargs)
        noise = None
    else:
        env = make_confounded_env(env_name, seed=seed, max_steps=max_steps, env_kwargs=env_kwargs, **confounding)
        noise = env.transform
    runs = []
    try:
        with torch.random.fork_rng(devices=[]):
            for i in range(episodes):
                env.set_seed(seed + i)
                if noise is not None:
                    noise.set_seed(seed + i)
                torch.manual_seed(seed + i)
                with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
                    runs.append(env.rollout(max_steps, policy, break_when_any_done=True, auto_cast_to_device=False,
                                            callback=step_done))
    finally:
        env.close()
    return runs
