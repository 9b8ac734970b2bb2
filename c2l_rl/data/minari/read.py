"""Reading a local Minari dataset as ``[N, T]`` demonstrations (:func:`from_minari`); nothing is downloaded.

It takes an id in the local Minari root, a dataset folder, a ``minari.MinariDataset`` or a torchrl
``MinariExperienceReplay`` (:mod:`~c2l_rl.data.minari.replay`); infos entries become keys (as the card of a
dataset written by :func:`~c2l_rl.data.minari.to_minari` says), and a dataset that records no simulator
state warns (:class:`NoSimStateWarning`).
"""
from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Union

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.utils import NestedKey

from c2l_rl.data.minari.episode import CARD_FORMAT, CARD_KEY, DATASET_ID, NATIVE_KEYS, ROOT_FLAGS, MinariEpisode
from c2l_rl.data.minari.library import datasets_root, import_minari
from c2l_rl.data.minari.replay import episodes_from_replay, is_replay_buffer, replay_source
from c2l_rl.data.minari.tree import as_path, get_path, key_name, tree_leaves

#: Infos entries :func:`from_minari` reads ``sim_state`` from, first found wins.
SIM_STATE_SOURCES = ("sim_state", "state")

_OFFLINE_NOTE = (
    "Stage I, BC, ResiduIL and C2L* run on it offline; C2L and DoubIL need 'sim_state' to restore the simulator."
)

InfoPath = Union[str, tuple, Sequence]


class NoSimStateWarning(UserWarning):
    """The Minari dataset records no simulator state: the demonstrations have no ``sim_state``."""


def _episode_from_minari(episode) -> MinariEpisode:
    arrays = {}
    for name in ("observations", "actions"):
        value = getattr(episode, name)
        if not isinstance(value, np.ndarray):
            raise ValueError(
                f"from_minari needs array (Box) {name}; episode {episode.id} has {type(value).__name__} {name} "
                "(Dict/Tuple spaces): flatten them into one vector first."
            )
        if not np.issubdtype(value.dtype, np.number):
            raise ValueError(f"from_minari needs numeric {name}; episode {episode.id} has dtype {value.dtype}.")
        arrays[name] = value if value.ndim > 1 else value.reshape(-1, 1)
    if not np.issubdtype(arrays["actions"].dtype, np.floating):
        raise ValueError(
            f"c2l_rl imitates continuous (Box) actions; episode {episode.id} has {arrays['actions'].dtype} actions."
        )
    return MinariEpisode(arrays["observations"], arrays["actions"], np.asarray(episode.rewards),
                         np.asarray(episode.terminations, dtype=bool), np.asarray(episode.truncations, dtype=bool),
                         dict(episode.infos or {}), int(episode.id))


def _open(dataset, root) -> tuple[list[MinariEpisode], dict]:
    """Episodes and facts (id, card, description) of any accepted ``dataset`` argument."""
    if is_replay_buffer(dataset):
        source = replay_source(dataset)
        if source is not None:
            episodes, facts = _open(source, None)
            facts.update(source="torchrl.MinariExperienceReplay", dataset_id=dataset.dataset_id, read_from=source)
            return episodes, facts
        facts = {"source": "torchrl.MinariExperienceReplay", "dataset_id": dataset.dataset_id}
        return episodes_from_replay(dataset), facts
    minari = import_minari()
    if isinstance(dataset, (str, os.PathLike)):
        path = Path(dataset).expanduser()
        data_dir = next((d for d in (path / "data", path) if (d / "metadata.json").is_file()), None)
        if data_dir is not None:
            with _unreadable_as_value_error(str(dataset), data_dir):
                dataset = minari.MinariDataset(data_dir)
        elif isinstance(dataset, str) and DATASET_ID.match(dataset):
            with datasets_root(root):
                from minari.storage.datasets_root_dir import get_dataset_path

                if not (get_dataset_path(dataset) / "data").exists():
                    local = sorted(minari.list_local_datasets())
                    raise ValueError(
                        f"No local Minari dataset {dataset!r} under {get_dataset_path()} (nothing is downloaded); "
                        f"local datasets: {local or 'none'}. Pass a path, root=..., or a minari.MinariDataset."
                    )
                with _unreadable_as_value_error(dataset, get_dataset_path(dataset) / "data"):
                    dataset = minari.load_dataset(dataset, download=False)
        else:
            raise ValueError(
                f"{str(dataset)!r} is neither a Minari dataset folder (no metadata.json in it or in its data/) nor a "
                "dataset id of the form '(namespace/)name-v<version>'."
            )
    if not isinstance(dataset, minari.MinariDataset):
        raise ValueError(
            "dataset must be a local Minari dataset id, a path, a minari.MinariDataset or a torchrl "
            f"MinariExperienceReplay; got {type(dataset).__name__}."
        )
    with _unreadable_as_value_error(dataset.id, getattr(dataset.storage, "data_path", None)):
        metadata = dataset.storage.metadata
        facts = {"source": "minari", "dataset_id": dataset.id, "card": metadata.get(CARD_KEY),
                 "description": metadata.get("description")}
        return [_episode_from_minari(e) for e in dataset.iterate_episodes()], facts


@contextlib.contextmanager
def _unreadable_as_value_error(name: str, folder):
    """h5py's bare ``OSError`` on a corrupted or truncated file, as a ``ValueError`` naming the dataset."""
    try:
        yield
    except OSError as err:
        where = f" in {folder}" if folder is not None else ""
        raise ValueError(
            f"Cannot read the Minari dataset {name!r}{where}: {err}. Its data file is corrupted or truncated; "
            "write it again (to_minari(..., overwrite=True)) or restore it from its source."
        ) from err


def _default_mapping(card, episodes: list[MinariEpisode]) -> tuple[dict, str | None]:
    """``{output key: info path}`` from the card, else ``sim_state`` from :data:`SIM_STATE_SOURCES`."""
    mapping: dict[tuple[str, ...], tuple[tuple[str, ...], ...]] = {}
    if isinstance(card, Mapping) and card.get("format") == CARD_FORMAT:
        for entry in card["infos"]:
            key = tuple(entry["key"])
            if entry["root"]:
                mapping[key] = (key,)
            if entry["next"] == "shared":
                mapping[("next", *key)] = (key,)
            elif entry["next"] == "separate":
                mapping[("next", *key)] = (("next", *key),)
        return mapping, "sim_state" if ("sim_state",) in mapping else None
    source = next((s for s in SIM_STATE_SOURCES if get_path(episodes[0].infos, (s,)) is not None), None)
    if source is not None:
        mapping[("sim_state",)] = mapping[("next", "sim_state")] = ((source,),)
    return mapping, source


def _user_mapping(keys: Mapping) -> dict:
    if not isinstance(keys, Mapping):
        raise ValueError(f"keys must map output keys to infos entries, e.g. {{'sim_state': 'env_state'}}; got {keys!r}.")
    out = {}
    for key, source in keys.items():
        key = as_path(key)
        if key in NATIVE_KEYS or key[0] == "collector" or key == ("next",):
            raise ValueError(f"keys cannot redefine {key_name(key)!r}; it comes from the episode arrays.")
        if source is None:
            out[key] = None
        elif isinstance(source, str) or (isinstance(source, tuple) and all(isinstance(s, str) for s in source)):
            out[key] = (as_path(source),)
        elif isinstance(source, Sequence) and source:
            out[key] = tuple(as_path(s) for s in source)
        else:
            raise ValueError(f"keys[{key!r}] must be an infos entry (str or tuple), a list of them, or None; got {source!r}.")
    return out


def _info_value(episode: MinariEpisode, sources: tuple[tuple[str, ...], ...], out_key) -> np.ndarray:
    parts = []
    for path in sources:
        value = get_path(episode.infos, path)
        if value is None:
            present = [key_name(p) for p, _ in tree_leaves(episode.infos)]
            raise ValueError(
                f"Episode {episode.id} has no infos entry {key_name(path)!r} for {key_name(out_key)!r}; "
                f"its infos are {present or 'empty'}."
            )
        leaves = [v for _, v in tree_leaves(value)] if isinstance(value, Mapping) else [value]
        for leaf in leaves:
            leaf = np.asarray(leaf)
            if leaf.shape[:1] != (len(episode) + 1,):
                raise ValueError(
                    f"Infos entry {key_name(path)!r} of episode {episode.id} has {leaf.shape[0] if leaf.ndim else 0} "
                    f"entries; Minari infos hold one per observation ({len(episode) + 1})."
                )
            if not (np.issubdtype(leaf.dtype, np.number) or leaf.dtype == bool):
                raise ValueError(f"Infos entry {key_name(path)!r} is not numeric (dtype {leaf.dtype}).")
            parts.append(leaf if len(sources) == 1 and len(leaves) == 1 else leaf.reshape(leaf.shape[0], -1))
    return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=-1)


def _assemble(episodes: list[MinariEpisode], mapping: dict, traj_ids: list[int], horizon: int = 0) -> TensorDict:
    n, lengths = len(episodes), [len(e) for e in episodes]
    horizon = max(*lengths, horizon)
    out: dict[tuple[str, ...], torch.Tensor] = {}

    def put(key, e: int, value: np.ndarray, dtype=None) -> None:
        value = torch.from_numpy(np.ascontiguousarray(value))
        if dtype is not None:
            value = value.to(dtype)
        if key not in out:
            out[key] = torch.zeros(n, horizon, *value.shape[1:], dtype=value.dtype)
        elif out[key].shape[2:] != value.shape[1:]:
            raise ValueError(
                f"{key_name(key)!r} has shape {tuple(value.shape[1:])} in episode {episodes[e].id} but "
                f"{tuple(out[key].shape[2:])} before; every episode must have the same shapes."
            )
        out[key][e, : value.shape[0]] = value

    for e, ep in enumerate(episodes):
        length = len(ep)
        if length < 1 or ep.observations.shape[0] != length + 1:
            raise ValueError(
                f"Episode {ep.id} has {ep.observations.shape[0]} observations for {length} actions; Minari "
                "episodes hold one more observation than actions (and at least one step)."
            )
        for name, value in (("rewards", ep.rewards), ("terminations", ep.terminations), ("truncations", ep.truncations)):
            if value.shape[:1] != (length,):
                raise ValueError(f"Episode {ep.id} has {value.shape[:1]} {name} for {length} actions.")
        reward = ep.rewards.reshape(length, -1) if ep.rewards.ndim <= 1 else ep.rewards
        put(("observation",), e, ep.observations[:-1], torch.float32)
        put(("next", "observation"), e, ep.observations[1:], torch.float32)
        put(("action",), e, ep.actions, torch.float32)
        put(("next", "reward"), e, reward, torch.float32)
        put(("next", "terminated"), e, ep.terminations.reshape(length, 1), torch.bool)
        put(("next", "truncated"), e, ep.truncations.reshape(length, 1), torch.bool)
        for key, sources in mapping.items():
            value = _info_value(ep, sources, key)
            value = value[1:] if key[0] == "next" else value[:-1]
            put(key, e, value, torch.float64 if key[-1] == "sim_state" else None)
    out[("next", "done")] = out[("next", "terminated")] | out[("next", "truncated")]
    for flag in ROOT_FLAGS:
        out.setdefault(flag, torch.zeros(n, horizon, 1, dtype=torch.bool))
    steps = torch.arange(horizon).expand(n, horizon)
    mask = steps < torch.tensor(lengths).unsqueeze(1)
    out[("collector", "mask")] = mask
    ids = torch.tensor(traj_ids, dtype=torch.int64).unsqueeze(1)
    out[("collector", "traj_ids")] = torch.where(mask, ids, torch.full_like(steps, -1))
    return TensorDict({k if len(k) > 1 else k[0]: v for k, v in out.items()}, batch_size=[n, horizon])


def from_minari(
    dataset,
    *,
    keys: Mapping[NestedKey, InfoPath | None] | None = None,
    root: str | os.PathLike | None = None,
    return_metadata: bool = False,
) -> TensorDict | tuple[TensorDict, dict]:
    """Reads a local Minari dataset as ``[N, T]`` demonstrations (``docs/design.md``). Never downloads.

    One episode per row, zero-padded to the longest, with ``("collector", "mask")`` /
    ``("collector", "traj_ids")``, float32 observations, actions and rewards. An info entry ``e`` of an episode
    of ``L`` steps (:class:`~c2l_rl.data.minari.episode.MinariEpisode`) becomes a root key from ``e[:L]`` (the
    value at the state ``s_t``) and a ``("next", ...)`` key from ``e[1:]``. ``sim_state`` (root and next) is
    read from the infos ``"sim_state"`` or ``"state"`` where the dataset records one; where it records none,
    the data has no ``sim_state``, a :class:`NoSimStateWarning` says so, and the returned metadata has
    ``has_sim_state = False``: Stage I, BC, ResiduIL and C2L* run on such data, C2L and DoubIL (which
    restore the simulator) do not. A dataset written by :func:`~c2l_rl.data.minari.to_minari` is read as its
    card says, so the written data comes back unchanged.

    Args:
        dataset: a dataset id in the local Minari root (``root``, else ``MINARI_DATASETS_PATH``, else
            ``~/.minari/datasets``), a path to a Minari dataset folder, a ``minari.MinariDataset``, or a
            torchrl ``MinariExperienceReplay`` (flat or ``split_trajs=True``; build it with
            ``download=False`` or ``load_from_local_minari=True``).

    Keyword Args:
        keys: extra or changed infos to import, ``{output key: infos entry}``: the output root key
            gets ``entry[:L]`` and an output ``("next", key)`` gets ``entry[1:]``. An entry is a name,
            a tuple path into nested infos, or a list of them (flattened and concatenated, e.g.
            ``{"sim_state": ["qpos", "qvel"]}``); ``None`` drops a default key. Mapping ``sim_state``
            also maps ``("next", "sim_state")`` unless that is given too. A ``sim_state`` only
            restores in an env whose ``sim_state`` layout it matches.
        root: the local Minari root to look ids up in.
        return_metadata: also return a dict of facts: ``source``, ``dataset_id``, ``num_episodes``,
            ``num_steps``, ``episode_ids``, ``has_sim_state``, ``sim_state_source``, ``card`` (the
            ``"c2l_rl"`` entry of datasets written by :func:`to_minari`), ``description``,
            ``unused_infos`` (infos entries not imported).

    Returns:
        the ``[N, T]`` TensorDict, or ``(data, metadata)`` with ``return_metadata=True``.

    Raises:
        ValueError: for an id not found locally, a non-Box observation or action space, infos of the
            wrong length, or inconsistent shapes between episodes.
        ImportError: when minari (with h5py) is not installed.

    Warns:
        NoSimStateWarning: when the dataset records no simulator state.

    Examples:
        >>> import tempfile
        >>> from c2l_rl import make_env
        >>> from c2l_rl.data.collection import collect_demonstrations
        >>> from c2l_rl.data.minari import to_minari
        >>> data = collect_demonstrations("Linear", make_env("Linear").base_env.expert_policy(), 2, max_steps=5,
        ...                               seed=0, confounding=dict(duration=2, scale=0.5))
        >>> tmp = tempfile.TemporaryDirectory()
        >>> folder = to_minari(data, "c2l/linear-v0", root=tmp.name).storage.data_path
        >>> back, meta = from_minari(folder, return_metadata=True)
        >>> meta["has_sim_state"], back["sim_state"].shape
        (True, torch.Size([2, 5, 5]))
        >>> tmp.cleanup()
    """
    episodes, facts = _open(dataset, root)
    if not episodes:
        raise ValueError(f"The Minari dataset {facts.get('dataset_id')!r} holds no episode.")
    mapping, source = _default_mapping(facts.get("card"), episodes)
    if keys is not None:
        user = _user_mapping(keys)
        if ("sim_state",) in user:  # sim_state comes with its next value (docs/design.md)
            user.setdefault(("next", "sim_state"), user[("sim_state",)])
        for key, value in user.items():
            if value is None:
                mapping.pop(key, None)
            else:
                mapping[key] = value
        sim = mapping.get(("sim_state",))
        source = None if sim is None else ",".join(key_name(p) for p in sim)
    card = facts.get("card")
    card_ids = card.get("traj_ids") if isinstance(card, Mapping) else None
    if isinstance(card_ids, list) and all(0 <= e.id < len(card_ids) for e in episodes):
        traj_ids = [int(card_ids[e.id]) for e in episodes]  # the ids the written data had
    else:
        traj_ids = list(range(len(episodes)))
    shape = card.get("shape") if isinstance(card, Mapping) else None
    horizon = int(shape[1]) if isinstance(shape, list) and len(shape) == 2 else 0  # the written data's padding
    data = _assemble(episodes, mapping, traj_ids, horizon)
    has_sim_state = ("sim_state",) in mapping
    used = {p for sources in mapping.values() for p in sources}
    unused = sorted({key_name(p) for p, _ in tree_leaves(episodes[0].infos)
                     if not any(p[: len(u)] == u for u in used)})
    if not has_sim_state:
        warnings.warn(
            f"The Minari dataset {facts.get('dataset_id')!r} records no simulator state (no infos entry "
            f"{' or '.join(repr(s) for s in SIM_STATE_SOURCES)}): the demonstrations have no 'sim_state'. "
            f"{_OFFLINE_NOTE} Map a recorded state with keys={{'sim_state': ...}} if it is stored elsewhere.",
            NoSimStateWarning,
            stacklevel=2,
        )
    if not return_metadata:
        return data
    metadata = {
        **facts,
        "num_episodes": len(episodes),
        "num_steps": int(sum(len(e) for e in episodes)),
        "episode_ids": [e.id for e in episodes],
        "has_sim_state": has_sim_state,
        "sim_state_source": source if has_sim_state else None,
        "unused_infos": unused,
    }
    if not has_sim_state:
        metadata["warning"] = f"no sim_state: {_OFFLINE_NOTE}"
    return data, metadata
