"""``resample_from_iv``: simulator rollouts from the instrument ``s_{t-k}`` (C2L, DoubIL).

For every usable step ``t`` of annotated demonstrations (``iv_lag = k``, ``iv_mask``), :func:`resample_from_iv`
restores the simulator at the recorded state before action ``t - k`` and rolls an action model
(:data:`ACTION_MODELS`: ``"residual_blocks"``, the default, or ``"policy"``) ``k`` steps forward, ``S`` times: the
states reached carry none of the confounders of the demonstrated actions, and the ``S`` draws are independent given
``s_{t-k}``. :func:`usable_iv_steps` gives the steps that are resampled; the rollout envs and their batch sizes come from
:mod:`c2l_rl.envs.rollout`.

Design (the action models, the batch sizing): docs/stage2.md#resampling-from-the-instrument.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from tqdm import tqdm

from c2l_rl.envs.rollout import DEFAULT_MEMORY_BUDGET_MB, rollout_batch_size
from c2l_rl.envs.threads import one_thread
from c2l_rl.episodes import segment_episodes
from c2l_rl.validation import check_int, check_seed

__all__ = [
    "ACTION_MODELS",
    "NO_SIM_STATE_MESSAGE",
    "RESAMPLED_KEY",
    "SIMULATOR_NOISE",
    "resample_from_iv",
    "usable_iv_steps",
]

_MAX_SEED = 2**31 - 1

#: Where :func:`resample_from_iv` writes its draws by default (what C2L / DoubIL train on).
RESAMPLED_KEY = "resampled_observation"
#: The action models of :func:`resample_from_iv`.
ACTION_MODELS = ("residual_blocks", "policy")
#: Where the simulator's in-step randomness of a rollout comes from (see :func:`resample_from_iv`).
SIMULATOR_NOISE = ("block", "fresh", "recorded")

#: The error for data without ``sim_state`` (e.g. a Minari dataset that records no simulator state).
NO_SIM_STATE_MESSAGE = (
    "data has no 'sim_state' entry: C2L and DoubIL restore the simulator at the recorded state of every step "
    "(data from c2l_rl.collect_demonstrations, or a Minari dataset recording infos['sim_state']; "
    "from_minari(..., return_metadata=True) reports has_sim_state). Without it, use the offline methods: "
    "Stage I (c2l_rl.find_valid_iv), BC, ResiduIL or C2L* (train_policy('bc' | 'residuil' | 'c2l_star', ...))."
)

def resample_from_iv(
    env: EnvBase | Callable[[int], EnvBase],
    policy: TensorDictModuleBase,
    data: TensorDictBase,
    lag: int | None = None,
    *,
    num_samples: int = 2,
    seed: int | None = None,
    action_model: str = "residual_blocks",
    conditional: bool = True,
    simulator_noise: str | None = None,
    noise_entries: int = 2,
    action_noise: Callable[[int, int, int], torch.Tensor] | None = None,
    batch_size: int | None = None,
    memory_budget_mb: float = DEFAULT_MEMORY_BUDGET_MB,
    deterministic: bool = True,
    ridge: float = 1e-6,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    out_key: NestedKey = RESAMPLED_KEY,
    progress: bool = False,
) -> TensorDictBase:
    """Writes ``S = num_samples`` independent ``k``-step rollouts from ``s_{t-k}`` per usable step.

    The lag ``k`` is the one :class:`~c2l_rl.IVFinder` wrote under ``"iv_lag"``; the usable
    steps are ``data["iv_mask"]`` (and ``("collector", "mask")``). For each usable step
    ``(n, t)`` and sample ``j``: restore ``env`` at ``data["sim_state"][n, t - k]`` (the exact
    state before action ``t - k``), roll the action model (``action_model``) ``k`` steps, and
    store the observation reached as ``data[out_key][n, t, j]``. Other steps get zeros. Many
    states are restored at once in a batched env, in chunks of its batch size. If a rollout
    terminates before ``k`` steps, the terminal observation is kept.

    Cost: one restore and ``k`` env steps per rollout, plus one pass of ``policy`` over the
    data for the residuals; the measured throughput is in ``benchmarks/results/rollouts.txt`` (a
    ``ParallelEnv`` spreads the restores over cores).

    Args:
        env: the simulator, restorable with ``env.reset(td, set_state=True)`` (every
            :func:`c2l_rl.make_env` env, also inside ``SerialEnv``/``ParallelEnv``): an env
            with batch size ``[B]`` or ``[]`` (one at a time, slow), or a callable
            ``batch -> env`` (e.g. :class:`RolloutEnvFactory`), called once.
        policy: the rollout policy ``pi_1`` (``"observation"`` → ``"action"``), typically the BC policy.
        data: ``[N, T]`` demonstrations annotated by :class:`~c2l_rl.IVFinder`, with
            ``"sim_state"`` (``[N, T, dsim]``), ``observation_key`` and (for the residual
            blocks) ``action_key``.
        lag: deprecated: the lag is read from ``data["iv_lag"]``. If given it must match it
            (on data without ``iv_lag`` it selects the usable steps of :func:`usable_iv_steps`).

    Keyword Args:
        num_samples: rollouts per step ``S`` (``>= 2`` for the double-sample estimator). Defaults to 2.
        seed: seed of the block draws and fresh noise seeds; the same seed reproduces the output exactly.
        action_model: ``"residual_blocks"`` (default) or ``"policy"``
            (docs/stage2.md#resampling-from-the-instrument).
        conditional: with residual blocks, regress each block on its starting state (ridge,
            linear) and move that part to the instrument ``s_{t-k}``, so the residuals'
            conditional mean given the instrument is the demonstrations'. Defaults to True.
        simulator_noise: the in-step randomness of a rollout: ``"block"`` (replay the noise
            recorded with the residual block, default for residual blocks), ``"fresh"`` (new
            noise seeds, default for ``"policy"``) or ``"recorded"`` (the noise recorded after
            ``s_{t-k}``: replaying the recorded actions then reproduces the recorded states).
        noise_entries: how many trailing ``sim_state`` entries key the in-step randomness
            (the package's envs store ``(episode_seed, step)``: 2). ``"fresh"`` overwrites the
            first of them with new seeds, ``"block"`` copies all of them from the block's first step.
        action_noise: with ``action_model="policy"``, additive noise on the policy's actions: called once as
            ``action_noise(rollouts, k, seed)``, it returns a ``[rollouts, k, da]`` tensor (or array), row ``r`` for
            rollout ``r`` (the usable steps in order, ``S`` rollouts each). With the clean expert as ``policy`` and
            fresh confounders (:func:`c2l_rl.noise.confounded_action_noise`) it rolls the confounded expert: an
            oracle resampler, for diagnosis. ``None``: the policy's actions as they are.
        batch_size: batch of the env built when ``env`` is a callable. ``None`` (default) sizes
            it from ``memory_budget_mb`` (see :func:`rollout_batch_size`).
        memory_budget_mb: memory the rollout sub-envs may take when ``batch_size`` is ``None``;
            an explicit ``batch_size`` above what the budget allows is lowered to it.
        deterministic: roll the policy in deterministic mode (its mean/mode); ``False``
            samples stochastic policies.
        ridge: ridge penalty (relative to the data size) of the conditional residual fit.
        observation_key: the env's observation entry. Defaults to ``"observation"``.
        action_key: the demonstrated (commanded) action. Defaults to ``"action"``.
        out_key: where to write the ``[N, T, S, ds]`` result. Defaults to ``"resampled_observation"``.
        progress: show a tqdm bar of the rollouts done (C2L's resampling can take minutes).

    Returns:
        ``data``, with ``out_key`` written in place.

    Raises:
        ValueError: for data not annotated by ``IVFinder`` (or a ``lag`` that disagrees with
            its ``iv_lag``), missing or malformed ``sim_state``, an env that cannot be restored,
            lags crossing trajectory boundaries, or no usable step.

    Examples:
        >>> import torch
        >>> from c2l_rl import IVFinder, make_env, resample_from_iv
        >>> expert = make_env("Linear").base_env.expert_policy()
        >>> demos = make_env("Linear", seed=1).rollout(20, expert).unsqueeze(0)  # [1, 20]
        >>> demos = IVFinder(lag=2)(demos)
        >>> out = resample_from_iv(make_env("Linear", batch_size=[16]), expert, demos, num_samples=3, seed=0)
        >>> out["resampled_observation"].shape
        torch.Size([1, 20, 3, 3])
        >>> draws = out["resampled_observation"][0, 2:]
        >>> bool((draws[:, 0] != draws[:, 1]).any(-1).all())  # independent draws
        True
    """
    num_samples = check_int("num_samples", num_samples, minimum=1)
    seed = check_seed(seed)
    noise_entries = check_int("noise_entries", noise_entries, minimum=0)
    if action_model not in ACTION_MODELS:
        raise ValueError(f"action_model must be one of {ACTION_MODELS}, got {action_model!r}.")
    if simulator_noise is None:
        simulator_noise = "block" if action_model == "residual_blocks" else "fresh"
    if simulator_noise not in SIMULATOR_NOISE:
        raise ValueError(f"simulator_noise must be one of {SIMULATOR_NOISE}, got {simulator_noise!r}.")
    if simulator_noise == "block" and action_model != "residual_blocks":
        raise ValueError(
            "simulator_noise='block' replays the noise of residual blocks: use action_model='residual_blocks'."
        )
    if action_noise is not None and action_model != "policy":
        raise ValueError("action_noise adds noise to a policy's actions: use action_model='policy' (residual blocks "
                         "bring their own noise).")
    if batch_size is not None:
        batch_size = check_int("batch_size", batch_size, minimum=1)
    if not isinstance(data, TensorDictBase) or data.batch_dims != 2:
        raise ValueError(
            "data must be a [N, T] TensorDict of demonstrations (torchrl split_trajectories layout), "
            f"got {type(data).__name__} with batch size {getattr(data, 'batch_size', None)}."
        )
    n_traj, horizon = data.batch_size
    lag, valid = _lag_and_usable_steps(data, lag)
    sim_state = data.get("sim_state", default=None)
    if sim_state is None:
        raise ValueError(
            NO_SIM_STATE_MESSAGE
        )
    if sim_state.ndim != 3 or sim_state.shape[:2] != (n_traj, horizon):
        raise ValueError(f"sim_state must be [N, T, dsim] = [{n_traj}, {horizon}, dsim], got {tuple(sim_state.shape)}.")
    if noise_entries > sim_state.shape[-1]:
        raise ValueError(f"noise_entries={noise_entries} exceeds sim_state's {sim_state.shape[-1]} entries.")
    if simulator_noise != "recorded" and noise_entries == 0:
        simulator_noise = "recorded"  # nothing keys the simulator's randomness: nothing to redraw
    obs = data.get(observation_key, default=None)
    if obs is None or obs.ndim != 3:
        got = None if obs is None else tuple(obs.shape)
        raise ValueError(f"data needs a [N, T, ds] {observation_key!r} entry, got {got}.")

    idx_n, idx_t = valid.nonzero(as_tuple=True)
    if idx_n.numel() == 0:
        raise ValueError(f"No usable step for lag={lag}: every real step has t < {lag}.")
    sources = sim_state.cpu()[idx_n, idx_t - lag].to(torch.float64)  # [V, dsim]
    if not bool(torch.isfinite(sources).all()):
        raise ValueError("sim_state has NaN or inf entries at the instrument steps.")
    starts = sources.repeat_interleave(num_samples, dim=0)  # [V * S, dsim], sample-major per step
    rng = np.random.default_rng(seed)
    residuals = None
    if action_model == "residual_blocks":
        blocks = _ResidualBlocks.fit(data, policy, lag, observation_key=observation_key, action_key=action_key,
                                     conditional=conditional, ridge=ridge)
        z = obs.cpu()[idx_n, idx_t - lag].to(torch.float64).repeat_interleave(num_samples, dim=0)
        draw = torch.as_tensor(_distinct_draws(rng, blocks.num_blocks, idx_n.numel(), num_samples).reshape(-1))
        residuals = blocks.residuals(draw, z)  # [V * S, k, da]
        if simulator_noise == "block":
            starts[:, starts.shape[-1] - noise_entries:] = blocks.noise_keys(sim_state, noise_entries)[draw]
    if simulator_noise == "fresh":
        fresh = torch.as_tensor(rng.integers(0, _MAX_SEED, size=starts.shape[0]), dtype=torch.float64)
        starts[:, starts.shape[-1] - noise_entries] = fresh

    if action_noise is not None:
        residuals = _action_noise(action_noise, starts.shape[0], lag, int(rng.integers(0, _MAX_SEED)),
                                  data.get(action_key, default=None))

    own_env = not isinstance(env, EnvBase)
    if own_env and not callable(env):
        raise ValueError(f"env must be a TorchRL env or a callable batch -> env, got {type(env).__name__}.")
    with one_thread():  # the rollouts' float rounding then does not depend on the thread count
        if own_env:
            allowed = rollout_batch_size(env, memory_budget_mb=memory_budget_mb, num_rollouts=starts.shape[0])
            factory = env
            env = factory(allowed if batch_size is None else min(batch_size, allowed))
            if not isinstance(env, EnvBase):
                raise ValueError(f"The env factory must return a TorchRL env, got {type(env).__name__}.")
        try:
            states = _rollouts(env, policy, starts, residuals, lag, deterministic, observation_key, progress)
        finally:
            if own_env:
                env.close()
    out = torch.zeros(n_traj, horizon, num_samples, obs.shape[-1], dtype=obs.dtype, device=obs.device)
    out[idx_n, idx_t] = states.to(device=obs.device, dtype=obs.dtype).reshape(idx_n.numel(), num_samples, -1)
    data.set(out_key, out)
    return data


def _lag_and_usable_steps(data: TensorDictBase, lag: int | None) -> tuple[int, torch.Tensor]:
    """The lag (from ``iv_lag``) and the ``[N, T]`` usable steps; handles the deprecated ``lag`` argument."""
    n_traj, horizon = data.batch_size
    if lag is not None:
        lag = check_int("lag", lag, minimum=1)
        warnings.warn(
            "resample_from_iv reads the lag from data['iv_lag'] (written by IVFinder); the lag argument is "
            "deprecated and will be removed.", FutureWarning, stacklevel=3,
        )
    iv_lag = data.get("iv_lag", default=None)
    if iv_lag is None:
        if lag is None:
            raise ValueError(
                "data has no 'iv_lag' entry: annotate it with the instrument first, "
                "e.g. data = c2l_rl.IVFinder(lag=k)(data) (or IVFinder().fit(data) to find k)."
            )
        if lag >= horizon:
            raise ValueError(f"lag={lag} leaves no usable step in trajectories of length T={horizon}; use lag < T.")
        return lag, usable_iv_steps(data, lag)
    iv_mask = data.get("iv_mask", default=None)
    if iv_mask is None:
        raise ValueError("data has 'iv_lag' but no 'iv_mask'; annotate it with c2l_rl.IVFinder.")
    iv_mask = iv_mask.reshape(n_traj, horizon).bool().cpu()
    lags = torch.unique(iv_lag.reshape(n_traj, horizon).cpu()[iv_mask])
    if lags.numel() != 1:
        found = lags.tolist() or "none (iv_mask is all False)"
        raise ValueError(f"data['iv_lag'] must hold one lag on the usable steps, found {found}.")
    found = int(lags[0])
    if lag is not None and lag != found:
        raise ValueError(
            f"data was annotated with iv_lag {found} but lag={lag} was requested; "
            "re-annotate with IVFinder at this lag or drop the lag argument."
        )
    if found >= horizon:
        raise ValueError(f"iv_lag={found} leaves no usable step in trajectories of length T={horizon}.")
    return found, usable_iv_steps(data, found)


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
    lag = check_int("lag", lag, minimum=1)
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


def _distinct_draws(rng: np.random.Generator, population: int, rows: int, per_row: int) -> np.ndarray:
    """``[rows, per_row]`` uniform draws from ``range(population)``, distinct within a row when possible.

    Distinct blocks keep the ``S`` samples of a step from coinciding on small datasets; on large
    ones it changes almost nothing (collisions are rare), and it never correlates different steps.
    """
    draws = rng.integers(0, population, size=(rows, per_row))
    if per_row < 2 or population < per_row:
        return draws
    while True:
        ordered = np.sort(draws, axis=1)
        dup_rows = np.nonzero((ordered[:, 1:] == ordered[:, :-1]).any(1))[0]
        if dup_rows.size == 0:
            return draws
        for row in dup_rows:  # few rows: redraw the repeated entries of each
            values, first = np.unique(draws[row], return_index=True)
            repeated = np.setdiff1d(np.arange(per_row), first)
            draws[row, repeated] = rng.integers(0, population, size=repeated.size)


@dataclass
class _ResidualBlocks:
    """Blocks of ``k`` consecutive residuals ``a - pi_1(s)`` of one episode, optionally centred on their start state.

    ``residual block = gamma(phi(s_start)) + eta`` with ``phi = [1, s]`` and ``gamma`` a ridge fit;
    a draw for instrument ``z`` is ``gamma(phi(z)) + eta_b`` for a uniformly drawn block ``b``.
    """

    eta: torch.Tensor  # [B, k, da] float64
    gamma: torch.Tensor | None  # [ds + 1, k * da]
    z_mean: torch.Tensor
    z_scale: torch.Tensor
    start_positions: torch.Tensor  # [B] flat positions (n * T + t) of the blocks' first steps

    @property
    def num_blocks(self) -> int:
        return int(self.eta.shape[0])

    @classmethod
    def fit(cls, data, policy, lag, *, observation_key, action_key, conditional, ridge) -> "_ResidualBlocks":
        action = data.get(action_key, default=None)
        if action is None or action.ndim != 3:
            got = None if action is None else tuple(action.shape)
            raise ValueError(
                f"action_model='residual_blocks' needs the demonstrated actions: a [N, T, da] {action_key!r} "
                f"entry, got {got} (or use action_model='policy')."
            )
        seg = segment_episodes(data, keys={"observation": observation_key, "action": action_key})
        ends = torch.nonzero(seg.step >= lag - 1).flatten()
        if ends.numel() == 0:
            raise ValueError(f"No episode has {lag} steps: no residual block of length k={lag} can be drawn.")
        needed = {observation_key, action_key, *getattr(policy, "in_keys", [observation_key])}
        flat = data.select(*needed).reshape(-1)[seg.order]  # real steps, episode-major, time order
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            pred = torch.cat([
                policy(flat[lo: lo + 65536].copy()).get("action").detach().to(torch.float64).cpu()
                for lo in range(0, flat.shape[0], 65536)
            ])
        demo = flat.get(action_key).to(torch.float64).cpu()
        if pred.shape != demo.shape:
            raise ValueError(
                f"The policy's actions have shape {tuple(pred.shape[1:])}, the data's {tuple(demo.shape[1:])}."
            )
        resid = demo - pred
        if not bool(torch.isfinite(resid).all()):
            raise ValueError("The residuals a - pi_1(s) have NaN/inf entries: check the actions and the policy.")
        first = ends - (lag - 1)
        block = resid[first[:, None] + torch.arange(lag)]  # [B, k, da]
        z = flat.get(observation_key).to(torch.float64).cpu()[first]
        z_mean = z.mean(0)
        z_scale = z.std(0).clamp_min(1e-8) if z.shape[0] > 1 else torch.ones_like(z_mean)
        gamma = None
        eta = block
        if conditional and block.shape[0] > z.shape[1] + 1:
            phi = torch.cat([torch.ones(z.shape[0], 1, dtype=z.dtype), (z - z_mean) / z_scale], 1)
            penalty = ridge * phi.shape[0] * torch.eye(phi.shape[1], dtype=z.dtype)
            penalty[0, 0] = 0.0
            target = block.reshape(block.shape[0], -1)
            gamma = torch.linalg.solve(phi.T @ phi + penalty, phi.T @ target)
            eta = (target - phi @ gamma).reshape(block.shape)
        return cls(eta, gamma, z_mean, z_scale, seg.order[first])

    def residuals(self, draw: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """``[R, k, da]`` residual blocks for instruments ``z`` (``[R, ds]``) and drawn block indices."""
        eta = self.eta[draw]
        if self.gamma is None:
            return eta
        phi = torch.cat([torch.ones(z.shape[0], 1, dtype=z.dtype), (z - self.z_mean) / self.z_scale], 1)
        return eta + (phi @ self.gamma).reshape(eta.shape)

    def noise_keys(self, sim_state: torch.Tensor, entries: int) -> torch.Tensor:
        """``[B, entries]`` trailing ``sim_state`` entries (noise keys) at each block's first step."""
        flat = sim_state.reshape(-1, sim_state.shape[-1]).cpu().to(torch.float64)
        return flat[self.start_positions, flat.shape[-1] - entries:]


def _action_noise(action_noise, rollouts: int, lag: int, seed: int, actions) -> torch.Tensor:
    """The caller's additive action noise of every rollout, checked: ``[rollouts, lag, da]``, finite."""
    if not callable(action_noise):
        raise ValueError(f"action_noise must be a callable (rollouts, k, seed) -> [rollouts, k, da], got "
                         f"{type(action_noise).__name__}.")
    noise = torch.as_tensor(action_noise(rollouts, lag, seed), dtype=torch.float32)
    da = None if actions is None else actions.shape[-1]
    if noise.ndim != 3 or noise.shape[:2] != (rollouts, lag) or (da is not None and noise.shape[-1] != da):
        raise ValueError(f"action_noise must return [rollouts, k, da] = [{rollouts}, {lag}, {da or 'da'}], got "
                         f"{tuple(noise.shape)}.")
    if not bool(torch.isfinite(noise).all()):
        raise ValueError("action_noise returned NaN or inf entries.")
    return noise


def _rollouts(env, policy, starts, residuals, lag, deterministic, observation_key,
              progress: bool = False) -> torch.Tensor:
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
    bar = tqdm(total=starts.shape[0], desc="resampling", unit="rollout", disable=not progress, leave=False,
               mininterval=1.0)
    with torch.no_grad(), set_exploration_type(mode), bar:
        for lo in range(0, starts.shape[0], chunk):
            block = starts[lo : lo + chunk]
            n_real = block.shape[0]
            res = None if residuals is None else residuals[lo : lo + chunk]
            if n_real < chunk:  # fixed-size batched env: pad with copies, drop them after
                block = torch.cat([block, block[:1].expand(chunk - n_real, -1)])
                if res is not None:
                    res = torch.cat([res, res[:1].expand(chunk - n_real, -1, -1)])
            if env.batch_dims == 0:
                block = block[0]
                res = None if res is None else res[0]
            td = env.reset(TensorDict(sim_state=block, batch_size=env.batch_size), set_state=True)
            final = td.get(observation_key).clone()
            ended = torch.zeros(env.batch_size, dtype=torch.bool, device=final.device)
            for j in range(lag):
                td = policy(td)
                if res is not None:
                    action = td.get("action")
                    td.set("action", action + res[..., j, :].to(device=action.device, dtype=action.dtype))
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
            bar.update(n_real)
    return torch.cat(results)
