"""``resample_from_iv``: simulator rollouts from the instrument ``s_{t-k}`` (C2L, DoubIL).

For every usable step ``t`` of a demonstration (``t >= k``, real step) the simulator is
restored at the recorded state before action ``t - k`` and a policy (the BC policy
``pi_1``) is rolled ``k`` steps forward with fresh simulator randomness, ``S`` times. The
resulting ``s~_t`` depend on the past only through ``s_{t-k}``: none of the confounders
that drove the demonstrated actions between ``t - k`` and ``t`` reach them.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from c2l_rl.envs.threads import keep_num_threads

__all__ = ["resample_from_iv", "usable_iv_steps"]

_MAX_SEED = 2**31 - 1


def resample_from_iv(
    env: EnvBase | Callable[[int], EnvBase],
    policy: TensorDictModuleBase,
    data: TensorDictBase,
    lag: int,
    *,
    num_samples: int = 1,
    seed: int | None = None,
    batch_size: int = 1024,
    deterministic: bool = True,
    noise_seed_index: int | None = -2,
    observation_key: NestedKey = "observation",
    out_key: NestedKey = "resampled_observation",
) -> TensorDictBase:
    """Writes ``S = num_samples`` ``lag``-step simulator rollouts from ``s_{t-lag}`` per step.

    For each usable step ``(n, t)`` and sample ``j``: restore ``env`` at
    ``data["sim_state"][n, t - lag]`` (the exact state before action ``t - lag``), give the
    restored state a fresh noise seed, roll ``policy`` ``lag`` steps, and store the
    observation reached as ``data[out_key][n, t, j]``. Many states are restored at once in a
    batched env and processed in chunks of the env's batch size.

    Usable steps are those of ``data["iv_mask"]`` when present (its ``iv_lag`` must equal
    ``lag``), else ``t >= lag`` on real steps of one trajectory (see :func:`usable_iv_steps`).
    Other steps get zeros.

    If a rollout terminates before ``lag`` steps, the terminal observation is kept.

    Cost: one restore and ``lag`` env steps per rollout. Measured (one thread, shared CPU):
    ~15-27k restores/s on ``make_env("Linear", batch_size=[1024])`` (its per-step noise draw
    dominates), ~100 rollouts/s on LunarLander and ~220 on HalfCheetah / Ant at lag 2 (a
    ``SerialEnv`` does not help in one process, and each of its pybullet envs costs ~0.15 s to
    build; a ``ParallelEnv`` spreads the restores over cores).

    Args:
        env: the simulator, restorable with ``env.reset(td, set_state=True)`` (every
            :func:`c2l_rl.make_env` env, also inside ``SerialEnv``/``ParallelEnv``): an env
            with batch size ``[B]`` (``B`` states per restore, e.g.
            ``make_env("Linear", batch_size=[1024])`` or ``ParallelEnv(8, make)``) or ``[]``
            (one at a time, slow), or a callable ``batch -> env`` building a batched env
            (called once with ``min(batch_size, number of rollouts)``).
        policy: the rollout policy ``pi_1`` (``"observation"`` → ``"action"``), typically the BC policy.
        data: ``[N, T]`` demonstrations with ``"sim_state"`` (``[N, T, dsim]``) and
            ``observation_key``.
        lag: the instrument lag ``k >= 1`` (rollout length).

    Keyword Args:
        num_samples: rollouts per step ``S`` (``>= 2`` for the double-sample estimator).
        seed: seed of the fresh noise seeds; the same seed reproduces the output exactly.
        batch_size: batch of the env built when ``env`` is a callable. Defaults to 1024.
        deterministic: roll the policy in deterministic mode (its mean/mode); ``False``
            samples stochastic policies.
        noise_seed_index: index in ``sim_state`` of the seed of the simulator's in-step
            randomness, overwritten with fresh seeds so that every rollout draws new noise
            (the package's envs store ``(episode_seed, step)`` last, hence -2). ``None``
            keeps the recorded seed (exact replay of the recorded noise, or a deterministic
            simulator).
        observation_key: the env's observation entry. Defaults to ``"observation"``.
        out_key: where to write the ``[N, T, S, ds]`` result. Defaults to ``"resampled_observation"``.

    Returns:
        ``data``, with ``out_key`` written in place.

    Raises:
        ValueError: for a lag < 1 or >= T, missing or malformed ``sim_state``, an env that
            cannot be restored, an ``iv_lag`` different from ``lag``, lags crossing
            trajectory boundaries, or no usable step.

    Examples:
        >>> import torch
        >>> from c2l_rl import make_env, resample_from_iv
        >>> env = make_env("Linear", seed=0, batch_size=[4])
        >>> expert = env.base_env.expert_policy()
        >>> demos = make_env("Linear", seed=1).rollout(20, expert).unsqueeze(0)  # [1, 20]
        >>> out = resample_from_iv(env, expert, demos, lag=2, num_samples=3, seed=0)
        >>> out["resampled_observation"].shape
        torch.Size([1, 20, 3, 3])
    """
    lag = _check_int("lag", lag, 1)
    num_samples = _check_int("num_samples", num_samples, 1)
    batch_size = _check_int("batch_size", batch_size, 1)
    if not isinstance(data, TensorDictBase) or data.batch_dims != 2:
        raise ValueError(
            "data must be a [N, T] TensorDict of demonstrations (torchrl split_trajectories layout), "
            f"got {type(data).__name__} with batch size {getattr(data, 'batch_size', None)}."
        )
    n_traj, horizon = data.batch_size
    if lag >= horizon:
        raise ValueError(f"lag={lag} leaves no usable step in trajectories of length T={horizon}; use lag < T.")
    sim_state = data.get("sim_state", default=None)
    if sim_state is None:
        raise ValueError(
            "data has no 'sim_state' entry: resampling restores the simulator at recorded states. "
            "Collect the demonstrations with a c2l_rl.make_env env (it records 'sim_state')."
        )
    if sim_state.ndim != 3 or sim_state.shape[:2] != (n_traj, horizon):
        raise ValueError(f"sim_state must be [N, T, dsim] = [{n_traj}, {horizon}, dsim], got {tuple(sim_state.shape)}.")
    if noise_seed_index is not None and not -sim_state.shape[-1] <= noise_seed_index < sim_state.shape[-1]:
        raise ValueError(f"noise_seed_index={noise_seed_index} is outside sim_state's {sim_state.shape[-1]} entries.")
    obs = data.get(observation_key, default=None)
    if obs is None or obs.ndim != 3:
        got = None if obs is None else tuple(obs.shape)
        raise ValueError(f"data needs a [N, T, ds] {observation_key!r} entry, got {got}.")

    valid = usable_iv_steps(data, lag)
    idx_n, idx_t = valid.nonzero(as_tuple=True)
    if idx_n.numel() == 0:
        raise ValueError(f"No usable step for lag={lag}: every real step has t < {lag}.")
    sources = sim_state.cpu()[idx_n, idx_t - lag].to(torch.float64)  # [V, dsim]
    if not bool(torch.isfinite(sources).all()):
        raise ValueError("sim_state has NaN or inf entries at the instrument steps.")
    starts = sources.repeat_interleave(num_samples, dim=0)  # [V * S, dsim], sample-major per step
    if noise_seed_index is not None:
        rng = np.random.default_rng(seed)
        fresh = torch.as_tensor(rng.integers(0, _MAX_SEED, size=starts.shape[0]), dtype=torch.float64)
        starts[:, noise_seed_index] = fresh

    own_env = not isinstance(env, EnvBase)
    if own_env:
        if not callable(env):
            raise ValueError(f"env must be a TorchRL env or a callable batch -> env, got {type(env).__name__}.")
        env = env(min(batch_size, starts.shape[0]))
        if not isinstance(env, EnvBase):
            raise ValueError(f"The env factory must return a TorchRL env, got {type(env).__name__}.")
    try:
        states = _rollouts(env, policy, starts, lag, deterministic, observation_key)
    finally:
        if own_env:
            with keep_num_threads():
                env.close()
    out = torch.zeros(n_traj, horizon, num_samples, obs.shape[-1], dtype=obs.dtype, device=obs.device)
    out[idx_n, idx_t] = states.to(device=obs.device, dtype=obs.dtype).reshape(idx_n.numel(), num_samples, -1)
    data.set(out_key, out)
    return data


def usable_iv_steps(data: TensorDictBase, lag: int) -> torch.Tensor:
    """``[N, T]`` bool: steps ``t`` whose instrument step ``t - lag`` exists in the same trajectory.

    Uses ``data["iv_mask"]`` when present (checking ``data["iv_lag"] == lag`` there), else
    ``t >= lag`` and both steps real (``("collector", "mask")``). Either way, when
    ``("collector", "traj_ids")`` is present the two steps must belong to one trajectory.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("collector", "mask"): torch.tensor([[True, True, True, False]])}, [1, 4])
        >>> usable_iv_steps(td, 1)
        tensor([[False,  True,  True, False]])
    """
    n_traj, horizon = data.batch_size
    t_index = torch.arange(horizon).expand(n_traj, horizon)
    mask = data.get(("collector", "mask"), default=None)
    if mask is None:
        mask = torch.ones(n_traj, horizon, dtype=torch.bool)
    mask = mask.reshape(n_traj, horizon).bool().cpu()
    shifted = torch.zeros_like(mask)
    shifted[:, lag:] = mask[:, :-lag]
    derived = mask & shifted & (t_index >= lag)
    iv_mask = data.get("iv_mask", default=None)
    if iv_mask is not None:
        iv_mask = iv_mask.reshape(n_traj, horizon).bool().cpu()
        iv_lag = data.get("iv_lag", default=None)
        if iv_lag is not None:
            lags = torch.unique(iv_lag.reshape(n_traj, horizon).cpu()[iv_mask])
            if lags.numel() and lags.tolist() != [lag]:
                raise ValueError(
                    f"data was annotated with iv_lag {lags.tolist()} but lag={lag} was requested; "
                    "re-annotate with IVFinder at this lag or pass the annotated lag."
                )
        if bool((iv_mask & ~derived).any()):
            raise ValueError(
                f"iv_mask marks steps with t < {lag} or padded steps as usable: it does not match lag={lag}."
            )
        valid = iv_mask
    else:
        valid = derived
    traj_ids = data.get(("collector", "traj_ids"), default=None)
    if traj_ids is not None:
        traj_ids = traj_ids.reshape(n_traj, horizon).cpu()
        same = torch.zeros_like(valid)
        same[:, lag:] = traj_ids[:, lag:] == traj_ids[:, :-lag]
        if bool((valid & ~same).any()):
            raise ValueError(
                f"Some lag-{lag} instruments cross a trajectory boundary (different traj_ids at t and t-{lag}): "
                "put one trajectory per row (torchrl.collectors.utils.split_trajectories)."
            )
    return valid


def _rollouts(env, policy, starts, lag, deterministic, observation_key) -> torch.Tensor:
    if not getattr(env, "_supports_set_state", False) or "sim_state" not in env.state_spec.keys(True, True):
        raise ValueError(
            f"{type(env).__name__} cannot be restored to a recorded 'sim_state' (it must support "
            "reset(td, set_state=True) and declare 'sim_state' in its state spec); use a c2l_rl.make_env "
            "env, or a SerialEnv/ParallelEnv of them."
        )
    if env.batch_dims > 1:
        raise ValueError(f"env must have batch size [] or [B], got {tuple(env.batch_size)}.")
    chunk = env.batch_size[0] if env.batch_dims == 1 else 1
    action_spec = env.action_spec
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    results = []
    with torch.no_grad(), set_exploration_type(mode):
        for lo in range(0, starts.shape[0], chunk):
            block = starts[lo : lo + chunk]
            n_real = block.shape[0]
            if n_real < chunk:  # fixed-size batched env: pad with copies, drop them after
                block = torch.cat([block, block[:1].expand(chunk - n_real, -1)])
            if env.batch_dims == 0:
                block = block[0]
            td = env.reset(TensorDict(sim_state=block, batch_size=env.batch_size), set_state=True)
            final = td.get(observation_key).clone()
            ended = torch.zeros(env.batch_size, dtype=torch.bool, device=final.device)
            for _ in range(lag):
                td = policy(td)
                if isinstance(action_spec, Bounded):
                    td.set("action", action_spec.project(td.get("action")))
                td = env.step(td)
                nxt = td.get(("next", observation_key))
                final = torch.where(ended.unsqueeze(-1), final, nxt)
                ended = ended | td.get(("next", "done")).reshape(env.batch_size).to(ended.device)
                td = step_mdp(td)
            if env.batch_dims == 0:
                final = final.unsqueeze(0)
            results.append(final[:n_real].cpu())
    return torch.cat(results)


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}.")
    return int(value)
