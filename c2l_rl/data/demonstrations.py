"""Confounded demonstration datasets: collect with a TorchRL collector, save, load, summarise.

A dataset is a ``[N, T]`` TensorDict in torchrl's ``split_trajectories`` layout
(see ``docs/design.md``): ``N`` complete trajectories padded to the longest ``T``,
``("collector", "mask")`` True on real steps, ``("collector", "traj_ids")`` the
trajectory index ``0..N-1`` (``-1`` on padding), and per step ``observation``,
``action`` (commanded), ``executed_action``, ``expert_action``, ``confounder``,
``confounding_noise``, ``confounder_history``, ``sim_state`` and the ``("next", ...)``
entries. Padded steps are all zeros.

Examples:
    >>> from c2l_rl import make_env
    >>> from c2l_rl.data.demonstrations import collect_demonstrations, summarize_demonstrations
    >>> expert = make_env("Linear").base_env.expert_policy()
    >>> data = collect_demonstrations("Linear", expert, 3, max_steps=20, seed=0,
    ...                               confounding=dict(duration=2, scale=0.5))
    >>> data.shape
    torch.Size([3, 20])
    >>> summary = summarize_demonstrations(data)
    >>> summary["num_trajectories"], summary["num_steps"]
    (3, 60)
"""
from __future__ import annotations

import datetime
import json
import math
import shutil
from collections.abc import Callable, Mapping
from functools import partial
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.transforms import Compose
from torchrl.envs.utils import ExplorationType

from c2l_rl.envs.registry import make_env
from c2l_rl.envs.threads import keep_num_threads
from c2l_rl.transforms.confounding import ConfoundingNoise

__all__ = [
    "METADATA_FILE",
    "REQUIRED_KEYS",
    "collect_demonstrations",
    "format_summary",
    "load_demonstration_metadata",
    "load_demonstrations",
    "make_confounded_env",
    "noise_autocorrelation",
    "save_demonstrations",
    "summarize_demonstrations",
]

#: Name of the metadata file written next to the memmap tensors.
METADATA_FILE = "c2l_demonstrations.json"
_FORMAT = "c2l_rl.demonstrations/1"

MASK_KEY = ("collector", "mask")
TRAJ_IDS_KEY = ("collector", "traj_ids")

#: Keys every demonstration dataset carries.
REQUIRED_KEYS = (
    "observation",
    "action",
    "executed_action",
    "expert_action",
    "confounder",
    "confounding_noise",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    MASK_KEY,
    TRAJ_IDS_KEY,
)


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}.")
    return value


# --------------------------------------------------------------------- envs
def make_confounded_env(
    env_name: str,
    *,
    duration: int = 2,
    distribution: str = "normal",
    scale: float = 1.0,
    seed: int | None = None,
    max_steps: int | None = None,
    num_envs: int = 1,
    parallel: bool = False,
    env_kwargs: Mapping | None = None,
    **confounding_kwargs,
) -> TransformedEnv:
    """``TransformedEnv(make_env(env_name), ConfoundingNoise(...))``, with the transform as the env's own.

    With ``num_envs > 1`` the clean envs are batched in a ``SerialEnv`` (or a
    ``ParallelEnv`` with ``parallel=True``) and the transform sits on the outer
    env. ``seed`` seeds the env(s) and the confounders (independent streams).

    Args:
        env_name: one of :data:`c2l_rl.ENV_NAMES`.

    Keyword Args:
        duration, distribution, scale: see :class:`~c2l_rl.ConfoundingNoise`.
        seed: seed of the env and of the confounders.
        max_steps: episode length limit (default: the env's own).
        num_envs: number of batched copies.
        parallel: batch with ``ParallelEnv`` (processes) instead of ``SerialEnv``.
        env_kwargs: passed to :func:`c2l_rl.make_env` (e.g. ``state_dim``).
        **confounding_kwargs: further :class:`~c2l_rl.ConfoundingNoise` arguments
            (``weights``, ``action_noise_scale``, ``shared``, ...).

    Examples:
        >>> env = make_confounded_env("Linear", duration=3, scale=0.5, seed=0, max_steps=10)
        >>> env.rollout(10)["confounder_history"].shape
        torch.Size([10, 3, 1])
    """
    _positive_int("num_envs", num_envs)
    factory = partial(make_env, env_name, max_steps=max_steps, **dict(env_kwargs or {}))
    if num_envs == 1:
        base = factory()
    else:
        base = (ParallelEnv if parallel else SerialEnv)(num_envs, factory)
    cn = ConfoundingNoise(duration, distribution=distribution, scale=scale, seed=seed, **confounding_kwargs)
    env = TransformedEnv(base, cn, auto_unwrap=False)
    if seed is not None:
        env.set_seed(seed)
    return env


def _find_confounding(env: EnvBase) -> ConfoundingNoise | None:
    while isinstance(env, TransformedEnv):
        transforms = env.transform.transforms if isinstance(env.transform, Compose) else [env.transform]
        for t in transforms:
            if isinstance(t, ConfoundingNoise):
                return t
        env = env.base_env
    return None


def _as_confounding(confounding) -> ConfoundingNoise:
    if isinstance(confounding, ConfoundingNoise):
        if confounding.__dict__.get("_container") is not None:
            raise ValueError("confounding= got a ConfoundingNoise already attached to an env; pass a fresh one.")
        return confounding
    if isinstance(confounding, Mapping):
        kwargs = dict(confounding)
        kwargs.pop("seed", None)  # collect_demonstrations seeds it
        duration = kwargs.pop("duration", 2)
        return ConfoundingNoise(duration, **kwargs)
    raise ValueError(
        f"confounding must be a ConfoundingNoise or a dict of its arguments, got {type(confounding).__name__}."
    )


def _build_env(env, *, confounding, num_envs: int, max_steps: int, parallel: bool):
    """Returns ``(env, confounding_transform, owns_env)``."""
    if isinstance(env, str):
        factory, given = partial(make_env, env, max_steps=max_steps), None
    elif isinstance(env, EnvBase):
        if num_envs > 1:
            raise ValueError(
                "num_envs > 1 needs an env factory (a callable returning one clean env) or an env name, "
                "not an env instance."
            )
        factory, given = None, env
    elif callable(env):
        factory, given = env, None
    else:
        raise ValueError(f"env must be an env name, a TorchRL env or an env factory, got {type(env).__name__}.")

    if num_envs > 1:
        try:
            base = (ParallelEnv if parallel else SerialEnv)(num_envs, factory)
        except RuntimeError as err:
            if "OUTER env" not in str(err):
                raise
            raise ValueError(
                "With num_envs > 1 the env factory must build a *clean* env (no ConfoundingNoise): "
                "collect_demonstrations puts the confounding on the outer batched env. Pass it as "
                "confounding=dict(duration=..., scale=...)."
            ) from err
        owns = True
    else:
        base = given if given is not None else factory()
        owns = given is None
    existing = _find_confounding(base)
    if existing is not None and confounding is not None:
        raise ValueError("The env already has a ConfoundingNoise transform; do not pass confounding= as well.")
    if existing is None and confounding is None:
        raise ValueError(
            "Demonstrations record the commanded, executed and clean expert actions, which ConfoundingNoise "
            "writes: pass confounding=dict(duration=..., distribution=..., scale=...) (scale=0.0 for clean "
            "demonstrations) or an env that has a ConfoundingNoise transform."
        )
    if not isinstance(env, str):
        # The env's own episode limit may be longer than max_steps (or absent).
        base = TransformedEnv(base, StepCounter(max_steps), auto_unwrap=False)
    if existing is not None:
        return base, existing, owns
    cn = _as_confounding(confounding)
    if isinstance(base, TransformedEnv):
        # Join the env's own Compose (one TransformedEnv layer less per step). There the
        # transform records through the collector's step_and_maybe_reset, which is all
        # collection uses, so its warning about bare env.step() does not apply.
        cn.__dict__["_warned_composed"] = True
        base.append_transform(cn)
        return base, cn, owns
    return TransformedEnv(base, cn), cn, owns


# --------------------------------------------------------------- collection
def collect_demonstrations(
    env,
    policy: Callable,
    num_trajectories: int,
    *,
    max_steps: int,
    seed: int,
    num_envs: int = 1,
    confounding: Mapping | ConfoundingNoise | None = None,
    parallel: bool = False,
    deterministic: bool = True,
    frames_per_batch: int | None = None,
    progress: bool = False,
) -> TensorDict:
    """Collects exactly ``num_trajectories`` complete confounded trajectories with a TorchRL collector.

    Trajectories are kept in the order they complete (ties between batched envs
    broken by env index); episodes still running when the last one completes are
    dropped. The result is a pure function of ``seed`` (env, confounders and any
    policy randomness are seeded from it).

    Args:
        env: an env name (built with :func:`c2l_rl.make_env`), a TorchRL env, or a
            factory returning one. It must either carry a
            :class:`~c2l_rl.ConfoundingNoise` already (single env only) or be clean,
            with ``confounding`` given. With ``num_envs > 1`` pass a name or a
            factory of a clean env: the envs are batched and the confounding is put
            on the outer env.
        policy: a TensorDict actor reading ``"observation"`` and writing ``"action"``.
        num_trajectories: ``N >= 1``.

    Keyword Args:
        max_steps: episode length limit ``>= 1`` (episodes are truncated there).
        seed: seed of everything random.
        num_envs: batched envs to collect with.
        confounding: a fresh :class:`~c2l_rl.ConfoundingNoise` or a dict of its
            arguments (its seed is set from ``seed``).
        parallel: batch with ``ParallelEnv`` (processes) instead of ``SerialEnv``.
        deterministic: run the policy in deterministic exploration mode (an expert's
            mean action).
        frames_per_batch: collector batch size (default ``min(max_steps, 256)`` steps of
            every batched env).
        progress: show a tqdm bar of completed trajectories.

    Returns:
        a ``[N, T]`` TensorDict (see the module docstring), ``T`` the longest trajectory.

    Raises:
        ValueError: for invalid arguments, or an env without confounding and no
            ``confounding``.

    Examples:
        >>> from c2l_rl import make_env
        >>> expert = make_env("Linear").base_env.expert_policy()
        >>> data = collect_demonstrations("Linear", expert, 2, max_steps=5, seed=0,
        ...                               confounding=dict(duration=3, scale=0.1))
        >>> data["collector", "mask"].all().item(), data["confounder_history"].shape
        (True, torch.Size([2, 5, 3, 1]))
    """
    _positive_int("num_trajectories", num_trajectories)
    _positive_int("max_steps", max_steps)
    _positive_int("num_envs", num_envs)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}.")
    if not callable(policy):
        raise ValueError(f"policy must be a TensorDict actor (callable), got {type(policy).__name__}.")
    if frames_per_batch is not None:
        _positive_int("frames_per_batch", frames_per_batch)

    env, cn, owns_env = _build_env(env, confounding=confounding, num_envs=num_envs, max_steps=max_steps,
                                   parallel=parallel)
    if frames_per_batch is None:
        frames_per_batch = max(env.batch_size.numel(), 1) * min(max_steps, 256)
    env.set_seed(seed)
    cn.set_seed(seed)
    exploration = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        collector = Collector(
            env,
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=-1,
            exploration_type=exploration,
            auto_register_policy_transforms=False,
        )
        try:
            batches = _collect_until(collector, num_trajectories, progress=progress)
        finally:
            with keep_num_threads():
                collector.shutdown(close_env=owns_env)
    return _assemble(batches, num_trajectories)


def _collect_until(collector, num_trajectories: int, *, progress: bool) -> list[TensorDictBase]:
    bar = None
    if progress:
        from tqdm import tqdm  # an optional dependency (the recipes' extra)

        bar = tqdm(total=num_trajectories, desc="trajectories", unit="traj")
    batches, completed = [], 0
    try:
        for batch in collector:
            batch = batch.reshape(-1, batch.shape[-1])  # [envs, time], whatever the env batch shape
            batches.append(batch.clone())
            done = int(batch["next", "done"].sum())
            if bar is not None:
                bar.update(min(done, num_trajectories - completed))
            completed += done
            if completed >= num_trajectories:
                break
    finally:
        if bar is not None:
            bar.close()
    return batches


def _assemble(batches: list[TensorDictBase], num_trajectories: int) -> TensorDict:
    data = torch.cat(batches, dim=1)  # [num_envs, total_steps], time-contiguous per env
    done = data["next", "done"].reshape(data.shape)
    ends = done.nonzero()  # rows (env, t), sorted by env then t
    order = torch.argsort(ends[:, 1] * data.shape[0] + ends[:, 0])[:num_trajectories]  # completion order
    segments = []
    for env_index, t_end in ends[order].tolist():
        earlier = ends[(ends[:, 0] == env_index) & (ends[:, 1] < t_end), 1]
        start = int(earlier.max()) + 1 if len(earlier) else 0
        segments.append((env_index, start, t_end + 1))
    length = max(stop - start for _, start, stop in segments)
    out = torch.zeros_like(data[0, :length]).unsqueeze(0).expand(num_trajectories, length).clone()
    mask = torch.zeros(num_trajectories, length, dtype=torch.bool)
    traj_ids = torch.full((num_trajectories, length), -1, dtype=torch.int64)
    for i, (env_index, start, stop) in enumerate(segments):
        out[i, : stop - start] = data[env_index, start:stop]
        mask[i, : stop - start] = True
        traj_ids[i, : stop - start] = i
    out.set(MASK_KEY, mask)
    out.set(TRAJ_IDS_KEY, traj_ids)
    out.names = None
    return out


# ---------------------------------------------------------------- save/load
def _versions() -> dict:
    import gymnasium
    import numpy
    import tensordict
    import torchrl

    import c2l_rl

    return {
        "c2l_rl": c2l_rl.__version__,
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "gymnasium": gymnasium.__version__,
        "numpy": numpy.__version__,
    }


def _validate_dataset(data: TensorDictBase) -> None:
    if not isinstance(data, TensorDictBase):
        raise ValueError(f"Expected a TensorDict of demonstrations, got {type(data).__name__}.")
    if data.ndim != 2:
        raise ValueError(f"Demonstrations must be a [N, T] TensorDict, got batch shape {tuple(data.shape)}.")
    missing = [k for k in REQUIRED_KEYS if k not in data.keys(True)]
    if missing:
        raise ValueError(
            f"Demonstrations are missing the keys {missing}; collect them with collect_demonstrations "
            "(an env with ConfoundingNoise)."
        )
    if data.shape[0] < 1 or not bool(data.get(MASK_KEY).any()):
        raise ValueError("Demonstrations hold no real step (empty or all-padding data).")


def save_demonstrations(data: TensorDictBase, path, *, metadata: Mapping | None = None,
                        overwrite: bool = False) -> Path:
    """Saves a dataset as a memmap TensorDict directory plus ``c2l_demonstrations.json``.

    Args:
        data: a ``[N, T]`` dataset from :func:`collect_demonstrations`.
        path: the directory to create.

    Keyword Args:
        metadata: JSON-serialisable facts to record (env name, confounding
            arguments, seed, ...); versions, shape and keys are added.
        overwrite: replace an existing dataset directory at ``path``.

    Returns:
        the directory.

    Examples:
        >>> import tempfile
        >>> from c2l_rl import make_env
        >>> expert = make_env("Linear").base_env.expert_policy()
        >>> data = collect_demonstrations("Linear", expert, 2, max_steps=5, seed=0, confounding={})
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     _ = save_demonstrations(data, f"{tmp}/demos", metadata={"env": "Linear"})
        ...     bool((load_demonstrations(f"{tmp}/demos") == data).all())
        True
    """
    _validate_dataset(data)
    path = Path(path)
    meta = dict(metadata or {})
    try:
        json.dumps(meta)
    except TypeError as err:
        raise ValueError(f"metadata must be JSON-serialisable: {err}") from None
    if path.exists():
        if not overwrite:
            raise ValueError(f"{path} exists; pass overwrite=True to replace it.")
        if not (path / METADATA_FILE).exists():
            raise ValueError(f"{path} exists and is not a demonstrations directory; refusing to delete it.")
        shutil.rmtree(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data.memmap(path)
    mask = data.get(MASK_KEY)
    record = {
        "format": _FORMAT,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "shape": list(data.shape),
        "num_steps": int(mask.sum()),
        "keys": sorted(".".join(k) if isinstance(k, tuple) else k for k in data.keys(True, True)),
        "versions": _versions(),
        **meta,
    }
    (path / METADATA_FILE).write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    return path


def _check_dataset_dir(path) -> Path:
    path = Path(path)
    if not (path / METADATA_FILE).exists():
        raise ValueError(f"{path} is not a demonstrations directory (no {METADATA_FILE}); "
                         "write one with save_demonstrations.")
    return path


def load_demonstrations(path) -> TensorDict:
    """Loads a dataset saved by :func:`save_demonstrations` (memory-mapped; ``.clone()`` copies it to RAM).

    The returned TensorDict is unlocked: new keys (e.g. the IV annotations) can be added.
    """
    path = _check_dataset_dir(path)
    data = TensorDict.load_memmap(path)
    if data.is_locked:
        data.unlock_()
    return data


def load_demonstration_metadata(path) -> dict:
    """The metadata JSON written by :func:`save_demonstrations`."""
    return json.loads((_check_dataset_dir(path) / METADATA_FILE).read_text())


# ---------------------------------------------------------------- summaries
def noise_autocorrelation(noise: torch.Tensor, mask: torch.Tensor, max_lag: int) -> torch.Tensor:
    """Realised autocorrelation of a ``[N, T, D]`` series within trajectories, lags ``0..max_lag``.

    Pairs ``(t, t + lag)`` count only when both steps are real (``mask``); the
    series is centred by its mean over real steps and the autocovariance is
    pooled over dimensions, then divided by the lag-0 value. Lags without any
    pair give NaN.

    Examples:
        >>> x = torch.randn(4, 1000, 1)
        >>> r = noise_autocorrelation(x, torch.ones(4, 1000, dtype=torch.bool), 2)
        >>> r[0].item(), bool(r[1:].abs().max() < 0.1)
        (1.0, True)
    """
    if noise.ndim != 3 or mask.shape != noise.shape[:2]:
        raise ValueError(f"Expected noise [N, T, D] and mask [N, T]; got {tuple(noise.shape)} and "
                         f"{tuple(mask.shape)}.")
    if isinstance(max_lag, bool) or not isinstance(max_lag, int) or max_lag < 0:
        raise ValueError(f"max_lag must be an integer >= 0, got {max_lag!r}.")
    x = noise.double()
    mask = mask.bool()
    if not mask.any():
        raise ValueError("noise_autocorrelation needs at least one real step.")
    x = torch.where(mask[..., None], x - x[mask].mean(0), torch.zeros_like(x))
    values = []
    for lag in range(max_lag + 1):
        if lag >= x.shape[1]:
            values.append(float("nan"))
            continue
        pairs = mask[:, : x.shape[1] - lag] & mask[:, lag:]
        count = int(pairs.sum()) * x.shape[-1]
        prod = (x[:, : x.shape[1] - lag] * x[:, lag:]).sum(-1)
        values.append(float(prod[pairs].sum()) / count if count else float("nan"))
    acov = torch.tensor(values, dtype=torch.float64)
    return acov / acov[0]


def summarize_demonstrations(data: TensorDictBase, *, max_lag: int | None = None) -> dict:
    """Dataset statistics: sizes, returns, clipping and the realised noise process.

    Args:
        data: a ``[N, T]`` dataset.

    Keyword Args:
        max_lag: last lag of the noise autocorrelation (default ``duration + 2``).

    Returns:
        a dict with ``num_trajectories``, ``max_length``, ``num_steps``,
        ``mean_length``, ``mean_return``, ``std_return``, ``clipped_fraction``
        (share of action entries where the executed action differs from the
        commanded one), ``noise_std``, ``duration`` (from the confounder history,
        if recorded) and ``noise_autocorrelation`` (list, lags ``0..max_lag``).
        :func:`format_summary` prints it as a table.
    """
    _validate_dataset(data)
    mask = data.get(MASK_KEY).bool()
    lengths = mask.sum(1)
    rewards = data.get(("next", "reward")).reshape(*data.shape, -1).sum(-1)
    returns = (rewards * mask).sum(1).double()
    action, executed = data.get("action"), data.get("executed_action")
    noise = data.get("confounding_noise")
    duration = None
    if "confounder_history" in data.keys():
        duration = int(data.get("confounder_history").shape[-2])
    if max_lag is None:
        max_lag = (duration or 1) + 2
    acorr = noise_autocorrelation(noise.reshape(*data.shape, -1), mask, max_lag)
    return {
        "num_trajectories": int(data.shape[0]),
        "max_length": int(data.shape[1]),
        "num_steps": int(mask.sum()),
        "mean_length": float(lengths.double().mean()),
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()) if data.shape[0] > 1 else 0.0,
        "clipped_fraction": float((executed != action)[mask].double().mean()),
        "noise_std": float(noise[mask].double().std()),
        "duration": duration,
        "noise_autocorrelation": [round(v, 6) if math.isfinite(v) else v for v in acorr.tolist()],
    }


def format_summary(summary: Mapping) -> str:
    """A printable two-column table of :func:`summarize_demonstrations`'s dict."""
    rows = []
    for key, value in summary.items():
        if key == "noise_autocorrelation":
            continue
        if isinstance(value, float):
            value = f"{value:.4g}"
        rows.append((key, str(value)))
    for lag, value in enumerate(summary.get("noise_autocorrelation", [])):
        rows.append((f"noise autocorrelation, lag {lag}", f"{value:+.3f}"))
    width = max(len(k) for k, _ in rows)
    lines = [f"{'statistic'.ljust(width)}  value", f"{'-' * width}  {'-' * 10}"]
    lines += [f"{k.ljust(width)}  {v}" for k, v in rows]
    return "\n".join(lines)
