"""``sim_state`` recorded while collecting with ``minari.DataCollector``: :func:`sim_state_step_callback` (MuJoCo envs).

Pass ``step_data_callback=sim_state_step_callback()``; the recorded ``infos["sim_state"]`` is the one
:func:`c2l_rl.make_env`'s env records and restores, so the data read back supports C2L and DoubIL.
"""
from __future__ import annotations

import numpy as np

from c2l_rl.data.minari.library import import_minari
from c2l_rl.envs.backends import BACKENDS
from c2l_rl.envs.backends.base import SimStateBackend, detect_engine

_MAX_SEED = 2**31 - 1


def sim_state_step_callback(backend: type[SimStateBackend] | None = None, *, keep_env_infos: bool = False) -> type:
    """A ``minari.StepDataCallback`` class that records ``infos["sim_state"]`` in the library's layout.

    Pass it to ``minari.DataCollector(env, step_data_callback=sim_state_step_callback(), record_infos=True)``:
    at reset and after every step it stores ``[backend state..., episode_seed, step]``, the
    ``sim_state`` that :func:`c2l_rl.make_env`'s env of the same gymnasium id records and restores,
    so :func:`from_minari` data from it supports C2L and DoubIL. The episode-seed entry is the reset
    seed modulo ``2**31 - 1``; it only labels the episode, since MuJoCo steps draw no randomness.

    Args:
        backend: the :class:`~c2l_rl.envs.backends.base.SimStateBackend` class, e.g.
            :class:`~c2l_rl.envs.backends.mujoco.MujocoState`; default: the one of the env's engine in
            :data:`c2l_rl.envs.backends.BACKENDS`.

    Keyword Args:
        keep_env_infos: also keep the env's own infos. Off by default: ``DataCollector`` needs the
            same info keys at reset and at every step, and gymnasium's MuJoCo envs return fewer at
            reset (HalfCheetah: ``x_position`` only).

    Returns:
        the callback class (``DataCollector`` instantiates it).

    Raises:
        ValueError (when the collector first calls it): for an env of another engine than MuJoCo. Box2D's
            LunarLander rebuilds its terrain from the reset seed, which the collector's autoseeding
            hides from the backend, and PyBullet restores replay the library's canonical steps: collect
            those with :func:`c2l_rl.collect_demonstrations` and write them with :func:`to_minari`.

    Examples:
        >>> import gymnasium as gym
        >>> env = gym.make("Hopper-v5")
        >>> callback = sim_state_step_callback()()  # what DataCollector does with the class
        >>> obs, info = env.reset(seed=0)
        >>> callback(env=env, obs=obs, info=info)["info"]["sim_state"].shape
        (101,)
    """
    minari = import_minari()
    if backend is not None and not (isinstance(backend, type) and issubclass(backend, SimStateBackend)):
        raise ValueError(f"backend must be a SimStateBackend subclass (e.g. MujocoState); got {backend!r}.")
    chosen, keep = backend, bool(keep_env_infos)

    class SimStateStepDataCallback(minari.StepDataCallback):
        """Adds ``info["sim_state"]`` (see :func:`c2l_rl.data.minari.sim_state_step_callback`)."""

        def __init__(self):
            self._env = None
            self._backend: SimStateBackend | None = None
            self._step = 0

        def _backend_for(self, env) -> SimStateBackend:
            engine = detect_engine(env)
            cls = chosen or BACKENDS.get(engine)
            if engine != "mujoco" or cls is None or cls.engine != "mujoco":
                raise ValueError(
                    f"sim_state_step_callback records MuJoCo envs; {type(env).__name__} runs on {engine or 'no known engine'}. "
                    "Collect other envs with c2l_rl.collect_demonstrations and write them with to_minari."
                )
            return cls(env)  # not for_env: leave the collected env's observation space as it is

        def __call__(self, env, obs, info, action=None, rew=None, terminated=None, truncated=None):
            step_data = super().__call__(env=env, obs=obs, info=info, action=action, rew=rew,
                                         terminated=terminated, truncated=truncated)
            base = env.unwrapped
            if self._env is not base:
                self._backend, self._env = self._backend_for(base), base
            self._step = 0 if action is None else self._step + 1
            seed = getattr(base, "_np_random_seed", None)
            seed = int(seed) % _MAX_SEED if isinstance(seed, (int, np.integer)) and seed >= 0 else 0
            state = np.concatenate([self._backend.read(obs), [float(seed), float(self._step)]])
            step_data["info"] = {**step_data["info"], "sim_state": state} if keep else {"sim_state": state}
            return step_data

    return SimStateStepDataCallback
