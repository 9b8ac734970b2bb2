"""Writing ``[N, T]`` demonstrations as a local Minari dataset (:func:`to_minari`), with a card to read them back.

Every per-step key other than the transition goes to the infos; the card (the dataset metadata's ``"c2l_rl"``
entry, :data:`~c2l_rl.data.minari.episode.CARD_FORMAT`) records how the data was made, the infos layout, the
trajectory ids and the padded length, so that :func:`~c2l_rl.data.minari.from_minari` returns the written data.
"""
from __future__ import annotations

import datetime
import json
import os
import warnings
from collections.abc import Mapping
from typing import TYPE_CHECKING

import gymnasium
import numpy as np
import torch
from tensordict import TensorDictBase

from c2l_rl.data.minari.episode import CARD_FORMAT, CARD_KEY, DATASET_ID, NATIVE_KEYS, ROOT_FLAGS, MinariEpisode
from c2l_rl.data.minari.library import datasets_root, import_minari
from c2l_rl.data.minari.tree import as_path, key_name, set_path
from c2l_rl.envs.quiet import native_output_silenced
from c2l_rl.episodes import segment_episodes

if TYPE_CHECKING:
    from minari import MinariDataset


def _versions() -> dict:
    import importlib.metadata

    out = {}
    for package in ("c2l_rl", "torch", "torchrl", "tensordict", "gymnasium", "minari", "mujoco"):
        try:
            out[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            continue
    return out


def _episodes_from_demonstrations(data: TensorDictBase) -> tuple[list[MinariEpisode], list[dict], list[int]]:
    """Splits demonstrations into Minari-layout episodes; returns them, the card's infos layout and trajectory ids."""
    if not isinstance(data, TensorDictBase) or data.batch_dims not in (1, 2):
        raise ValueError(
            "data must be [N, T] demonstrations (or flat [M] steps with ('collector', 'traj_ids')) as a "
            f"TensorDict; got {type(data).__name__} with batch size {getattr(data, 'batch_size', None)}."
        )
    present = {as_path(k) for k in data.keys(True, True)}
    required = [("observation",), ("action",), ("next", "observation"), ("next", "reward"),
                ("next", "terminated"), ("next", "truncated")]
    missing = [key_name(k) for k in required if k not in present]
    if missing:
        raise ValueError(
            f"to_minari needs the keys {missing}, which the data lacks; pass demonstrations from "
            "c2l_rl.collect_demonstrations or any torchrl rollout split into trajectories."
        )
    seg = segment_episodes(data)
    total = seg.total

    def flat(key: tuple[str, ...]) -> np.ndarray:
        value = data.get(key)
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"to_minari writes tensors only; {key_name(key)!r} is a {type(value).__name__}.")
        return value.detach().cpu().reshape(total, *value.shape[data.batch_dims:]).numpy()

    order = seg.order.numpy()
    starts = np.concatenate([[0], np.cumsum(seg.episode_lengths.numpy())])
    real = np.zeros(total, dtype=bool)
    real[order] = True
    terminated, truncated = flat(("next", "terminated")), flat(("next", "truncated"))
    if ("next", "done") in present:
        done = flat(("next", "done"))
        if not np.array_equal(done[real], (terminated | truncated)[real]):
            raise ValueError("('next', 'done') differs from terminated | truncated on some steps; fix the done flags first.")

    infos: list[tuple[tuple[str, ...], np.ndarray | None, np.ndarray | None]] = []
    names = sorted({k[1:] if k[0] == "next" else k for k in present - NATIVE_KEYS if k[0] != "collector"})
    for key in names:
        root = flat(key) if key in present else None
        nxt = flat(("next", *key)) if ("next", *key) in present else None
        if key in ROOT_FLAGS and nxt is None and root is not None and not root[real].any():
            continue  # all False: from_minari rebuilds it
        infos.append((key, root, nxt))

    # "shared": the next value of step t is the root value of step t + 1 within every episode, so one
    # array of L + 1 entries holds both (sim_state, confounder_history, step_count, ...).
    not_last = np.ones(len(order), dtype=bool)
    not_last[starts[1:] - 1] = False
    here, after = order[:-1][not_last[:-1]], order[1:][not_last[:-1]]
    layout = []
    for key, root, nxt in infos:
        shared = root is not None and nxt is not None and np.array_equal(nxt[here], root[after], equal_nan=root.dtype.kind == "f")
        layout.append({"key": list(key), "root": root is not None,
                       "next": None if nxt is None else ("shared" if shared else "separate")})

    obs, next_obs, action = flat(("observation",)), flat(("next", "observation")), flat(("action",))
    first_rows = order[starts[:-1]]
    traj_ids = (flat(("collector", "traj_ids"))[first_rows].reshape(-1).tolist() if ("collector", "traj_ids") in present
                else list(range(len(first_rows))))
    reward = flat(("next", "reward"))
    if reward.ndim == 2 and reward.shape[1] == 1:
        reward = reward[:, 0]
    episodes = []
    for e in range(len(starts) - 1):
        rows = order[starts[e] : starts[e + 1]]
        last = rows[-1:]
        ep_infos: dict = {}
        for (key, root, nxt), entry in zip(infos, layout):
            if root is not None:
                tail = nxt[last] if entry["next"] == "shared" else np.zeros_like(root[last])
                set_path(ep_infos, key, np.concatenate([root[rows], tail]))
            if entry["next"] == "separate":
                set_path(ep_infos, ("next", *key), np.concatenate([np.zeros_like(nxt[last]), nxt[rows]]))
        episodes.append(MinariEpisode(
            observations=np.concatenate([obs[rows], next_obs[last]]),
            actions=action[rows],
            rewards=reward[rows],
            terminations=terminated[rows].reshape(len(rows)),
            truncations=truncated[rows].reshape(len(rows)),
            infos=ep_infos,
            id=e,
        ))
    return episodes, layout, [int(i) for i in traj_ids]


def _describe(num_episodes: int, num_steps: int, env_name, layout: list[dict], meta: Mapping, data) -> str:
    keys = [key_name(tuple(e["key"])) for e in layout]
    meaning = {
        "sim_state": "the exact simulator state before step t (c2l_rl.restore_sim_state)",
        "expert_action": "the clean expert action pi_E(s_t)",
        "confounder": "the latent confounder u_t",
        "executed_action": "a_t clipped to the action bounds (what the simulator executed)",
        "confounding_noise": "sum_j c_j u_{t-j} + e_t, the noise added to the expert action",
        "confounder_history": "the last d confounders (the ConfoundingNoise state)",
    }
    parts = [
        f"Demonstrations written by c2l_rl ({CARD_FORMAT}): {num_episodes} trajectories, {num_steps} steps"
        + (f", env {env_name}" if env_name else "") + "."
    ]
    if "executed_action" in keys:
        parts.append("actions are the recorded (commanded) actions a_t = pi_E(s_t) + confounding, before clipping.")
    described = [f"{k}: {meaning[k]}" for k in keys if k in meaning]
    if described:
        parts.append("Per-step infos: " + "; ".join(described) + ".")
    others = [k for k in keys if k not in meaning]
    if others:
        parts.append("Other infos: " + ", ".join(others) + ".")
    parts.append("infos[key][t] belongs to step t; infos[key][L] is the value after the last step.")
    if "confounding" not in meta and "confounder_history" in keys:
        parts.append(f"Confounding: each confounder acts on d = {data.get('confounder_history').shape[-2]} "
                     "consecutive actions (from confounder_history).")
    for label in ("expert", "confounding", "seed", "collection"):
        if label in meta:
            parts.append(f"{label.capitalize()}: {json.dumps(meta[label], sort_keys=True)}.")
    return " ".join(parts)


def _gym_spec(env_name):
    """The gymnasium spec of ``env_name`` (``"HalfCheetah-v5"``, ``"gym:Pendulum-v1"``) or None."""
    if not isinstance(env_name, str):
        return None
    gym_id = env_name[len("gym:"):] if env_name.startswith("gym:") else env_name
    return gymnasium.registry.get(gym_id)


def to_minari(
    data: TensorDictBase,
    dataset_id: str,
    *,
    env_name: str | None = None,
    description: str | None = None,
    root: str | os.PathLike | None = None,
    metadata: Mapping | None = None,
    author: str | None = None,
    author_email: str | None = None,
    code_permalink: str | None = None,
    algorithm_name: str | None = None,
    overwrite: bool = False,
) -> MinariDataset:
    """Writes ``[N, T]`` demonstrations as a local Minari dataset (HDF5).

    Each episode of the data (one per row for collected demonstrations) becomes one Minari episode.
    ``actions`` are the demonstrations' ``action`` (the commanded action ``a_t``, before clipping); every
    other per-step key (``sim_state``, ``expert_action``, ``confounder``, ``executed_action``,
    ``confounding_noise``, ``confounder_history``, ``step_count``, ...) goes to the infos, entry ``t`` at step
    ``t`` and entry ``L`` the value after the last step (one array serves a key and its ``("next", key)`` when
    the next value of step ``t`` is the value of step ``t + 1``, as for ``sim_state``). The card (Minari's
    ``description`` plus a ``"c2l_rl"`` metadata entry) records the env, the collection facts given in
    ``metadata`` (``expert``, ``confounding``, ``seed``, ...), versions and how to read the infos back
    (layout, trajectory ids, padded length), so that ``from_minari(to_minari(data, id))`` returns ``data``
    unchanged: every key, dtype and padded step, for ``[N, T]`` data with one episode per row and zero
    padding (what :func:`c2l_rl.collect_demonstrations` returns); flat ``[M]`` steps come back as ``[N, T]``.

    Args:
        data: ``[N, T]`` demonstrations (e.g. from :func:`c2l_rl.collect_demonstrations`).
        dataset_id: a Minari id ``"(namespace/)name-v<version>"``, e.g. ``"c2l/halfcheetah-tcn3-v0"``.

    Keyword Args:
        env_name: the env the data comes from (a :func:`c2l_rl.make_env` name or a gymnasium id).
            A registered gymnasium id is also stored as the dataset's env spec
            (``MinariDataset.recover_environment``).
        description: your description; the generated facts are appended to it.
        root: the local Minari root to write under. Default: ``MINARI_DATASETS_PATH`` or ``~/.minari/datasets``.
        metadata: JSON-serialisable facts about the collection (``expert``, ``confounding``, ``seed``, ...).
        author, author_email, code_permalink, algorithm_name: Minari's card fields.
        overwrite: replace an existing local dataset with this id.

    Returns:
        the written ``minari.MinariDataset``.

    Raises:
        ValueError: for a malformed id, an existing dataset without ``overwrite``, data without the
            transition keys, inconsistent done flags, or metadata that is not JSON-serialisable.
        ImportError: when minari (with h5py) is not installed.

    Examples:
        >>> import tempfile
        >>> from c2l_rl import make_env
        >>> from c2l_rl.data.collection import collect_demonstrations
        >>> data = collect_demonstrations("Linear", make_env("Linear").base_env.expert_policy(), 2, max_steps=5,
        ...                               seed=0, confounding=dict(duration=2, scale=0.5))
        >>> tmp = tempfile.TemporaryDirectory()
        >>> dataset = to_minari(data, "c2l/linear-v0", env_name="Linear", metadata={"seed": 0}, root=tmp.name)
        >>> dataset.total_episodes, sorted(dataset[0].infos)[:3]
        (2, ['confounder', 'confounder_history', 'confounding_noise'])
        >>> dataset.storage.metadata["c2l_rl"]["metadata"]
        {'seed': 0}
        >>> tmp.cleanup()

        Written and read back by id, the data is unchanged:

        >>> from c2l_rl.data.minari import from_minari
        >>> expert = make_env("Linear").base_env.expert_policy()
        >>> data = collect_demonstrations("Linear", expert, 3, max_steps=8, seed=0,
        ...                               confounding=dict(duration=2, scale=0.5))
        >>> tmp = tempfile.TemporaryDirectory()
        >>> _ = to_minari(data, "c2l/linear-v0", env_name="Linear", root=tmp.name)
        >>> back = from_minari("c2l/linear-v0", root=tmp.name)
        >>> back.shape, bool((back == data).all())
        (torch.Size([3, 8]), True)
        >>> tmp.cleanup()
    """
    minari = import_minari()
    if not isinstance(dataset_id, str) or not DATASET_ID.match(dataset_id):
        raise ValueError(
            f"dataset_id must look like '(namespace/)name-v<version>', e.g. 'c2l/halfcheetah-v0'; got {dataset_id!r}."
        )
    meta = dict(metadata or {})
    try:
        json.dumps(meta)
    except TypeError as err:
        raise ValueError(f"metadata must be JSON-serialisable: {err}") from None
    if description is not None and not isinstance(description, str):
        raise ValueError(f"description must be a string; got {type(description).__name__}.")
    episodes, layout, traj_ids = _episodes_from_demonstrations(data)
    num_steps = sum(len(e) for e in episodes)
    facts = _describe(len(episodes), num_steps, env_name, layout, meta, data)
    card = {
        "format": CARD_FORMAT,
        "env_name": env_name,
        "shape": list(data.shape),
        "num_steps": num_steps,
        "infos": layout,
        "traj_ids": traj_ids,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "versions": _versions(),
        "metadata": meta,
    }
    from minari.data_collector import EpisodeBuffer
    from minari.storage.datasets_root_dir import get_dataset_path

    first = episodes[0]
    spaces = {
        "observation_space": gymnasium.spaces.Box(-np.inf, np.inf, first.observations.shape[1:], first.observations.dtype),
        "action_space": gymnasium.spaces.Box(-np.inf, np.inf, first.actions.shape[1:], first.actions.dtype),
    }
    buffers = [
        EpisodeBuffer(id=e.id, observations=e.observations, actions=e.actions, rewards=e.rewards,
                      terminations=e.terminations, truncations=e.truncations, infos=e.infos)
        for e in episodes
    ]
    with datasets_root(root):
        if get_dataset_path(dataset_id).exists():
            if not overwrite:
                raise ValueError(
                    f"A Minari dataset {dataset_id!r} exists in {get_dataset_path()}; pass overwrite=True to replace it."
                )
            minari.delete_dataset(dataset_id)
        with warnings.catch_warnings(), native_output_silenced():  # Minari builds the env: MuJoCo's C warnings
            # Minari warns about every card field left empty (author, permalink, eval env, ...).
            warnings.filterwarnings("ignore", message=r".*is set to None", category=UserWarning)
            warnings.filterwarnings("ignore", message=r"env_spec is None", category=UserWarning)
            dataset = minari.create_dataset_from_buffers(
                dataset_id, buffers, env=_gym_spec(env_name), description=f"{description}\n\n{facts}" if description else facts,
                author=author, author_email=author_email, code_permalink=code_permalink,
                algorithm_name=algorithm_name or "c2l_rl confounded expert", data_format="hdf5", **spaces,
            )
        dataset.storage.update_metadata({CARD_KEY: card})
    return dataset
