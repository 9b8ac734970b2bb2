"""``make_env``: one entry point for every benchmark environment, as a TorchRL env."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from torchrl.envs import Compose, EnvBase, RewardSum, StepCounter, TransformedEnv

__all__ = ["ENV_NAMES", "EnvInfo", "env_info", "make_base_env", "make_env"]


@dataclass(frozen=True)
class EnvInfo:
    """Static facts about a benchmark env."""

    name: str
    gym_id: str | None
    max_steps: int
    builder: Callable[..., EnvBase]


def _linear(**kwargs) -> EnvBase:
    from c2l_rl.envs.linear import LinearSystemEnv

    return LinearSystemEnv(**kwargs)


def _lunar_lander(**kwargs) -> EnvBase:
    from c2l_rl.envs.gym_envs import make_lunar_lander

    return make_lunar_lander(**kwargs)


def _bullet(gym_id: str) -> Callable[..., EnvBase]:
    def build(**kwargs) -> EnvBase:
        from c2l_rl.envs.gym_envs import make_bullet

        return make_bullet(gym_id, **kwargs)

    return build


_REGISTRY: dict[str, EnvInfo] = {
    info.name: info
    for info in (
        EnvInfo("Linear", None, 200, _linear),
        EnvInfo("LunarLanderContinuous", "LunarLander-v3", 1000, _lunar_lander),
        EnvInfo("HalfCheetahBullet", "HalfCheetahBulletEnv-v0", 1000, _bullet("HalfCheetahBulletEnv-v0")),
        EnvInfo("AntBullet", "AntBulletEnv-v0", 1000, _bullet("AntBulletEnv-v0")),
    )
}

#: The names :func:`make_env` accepts.
ENV_NAMES: tuple[str, ...] = tuple(_REGISTRY)


def env_info(name: str) -> EnvInfo:
    """The :class:`EnvInfo` of a benchmark env; unknown names list the valid ones."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"Unknown env {name!r}; valid names are {', '.join(ENV_NAMES)}.") from None


def make_base_env(name: str, **kwargs) -> EnvBase:
    """The raw env (with ``sim_state`` recording and restoring), without ``StepCounter``/``RewardSum``."""
    return env_info(name).builder(**kwargs)


def make_env(name: str, *, seed: int | None = None, max_steps: int | None = None, **kwargs) -> TransformedEnv:
    """Builds a benchmark env as a TorchRL env.

    The env has float32 ``"observation"``, records the exact simulator state under
    ``"sim_state"`` at every step and can be restored to a recorded state with
    ``env.reset(td_with_sim_state, set_state=True)`` (see :func:`c2l_rl.restore_sim_state`).
    A :class:`~torchrl.envs.StepCounter` truncates episodes at ``max_steps`` and a
    :class:`~torchrl.envs.RewardSum` records ``"episode_reward"``.

    Args:
        name: one of :data:`ENV_NAMES`.
        seed: seed of the env (episodes, state noise, engine dispersion).
        max_steps: episode length limit (default: the env's own, e.g. 1000; 200 for ``Linear``).
        **kwargs: passed to the env's builder (e.g. ``state_dim`` for ``Linear``).

    Examples:
        >>> env = make_env("Linear", seed=0)
        >>> td = env.rollout(3)
        >>> sorted(k for k in td.keys() if isinstance(k, str))
        ['action', 'done', 'episode_reward', 'next', 'observation', 'sim_state', 'step_count', 'terminated', 'truncated']
    """
    info = env_info(name)
    base = info.builder(**kwargs)
    env = TransformedEnv(base, Compose(StepCounter(max_steps or info.max_steps), RewardSum()))
    if seed is not None:
        env.set_seed(seed)
    return env
