"""Minari datasets in and out: :func:`from_minari` reads one as ``[N, T]`` demonstrations, :func:`to_minari` writes one.

`Minari <https://minari.farama.org>`_ is the standard offline-RL dataset format (D4RL's successor). A
Minari episode of ``L`` steps holds ``observations`` (``L + 1``: the reset observation, then one per
step), ``actions``, ``rewards``, ``terminations``, ``truncations`` (``L`` each) and ``infos``, a nested
dict of arrays of ``L + 1`` entries (the reset info, then the info of each step).

**In.** :func:`from_minari` turns a local Minari dataset (an id in the local Minari root, a path, a
``minari.MinariDataset``, or a torchrl ``MinariExperienceReplay``) into the library's ``[N, T]``
demonstrations (``docs/design.md``): one episode per row, zero-padded to the longest, with
``("collector", "mask")`` / ``("collector", "traj_ids")``, float32 observations, actions and rewards.
An info entry ``e`` becomes a root key from ``e[:L]`` (the value at the state ``s_t``) and a
``("next", ...)`` key from ``e[1:]``. ``sim_state`` (root and next) is read from the infos
``"sim_state"`` or ``"state"`` where the dataset records one; where it records none, the data has no
``sim_state``, a :class:`NoSimStateWarning` says so, and the returned metadata has
``has_sim_state = False``: Stage I, BC, ResiduIL and C2L* run on such data, C2L and DoubIL (which
restore the simulator) do not. Nothing is downloaded: ids are looked up in the local root only.

**Out.** :func:`to_minari` writes ``[N, T]`` demonstrations as a Minari dataset (HDF5). ``actions`` are
the demonstrations' ``action`` (the commanded action ``a_t``, before clipping); every other per-step key
(``sim_state``, ``expert_action``, ``confounder``, ``executed_action``, ``confounding_noise``,
``confounder_history``, ``step_count``, ...) goes to the infos, entry ``t`` at step ``t`` and entry
``L`` the value after the last step (one array serves a key and its ``("next", key)`` when the next
value of step ``t`` is the value of step ``t + 1``, as for ``sim_state``). The dataset card (Minari's
``description`` and a ``"c2l_rl"`` metadata entry) says how the data was made and how to read the
infos back (layout, trajectory ids, padded length), so that ``from_minari(to_minari(data, id))``
returns ``data`` unchanged: every key, dtype and padded step, for ``[N, T]`` data with one episode per
row and zero padding (what :func:`c2l_rl.collect_demonstrations` returns); flat ``[M]`` steps come
back as ``[N, T]``.

A torchrl ``MinariExperienceReplay`` is read from the Minari dataset it was built from when that is on
this machine (``load_from_local_minari=True``): torchrl 0.14.1 leaves the buffer's own storage empty.

Recording ``sim_state`` while collecting with ``minari.DataCollector``: pass
``step_data_callback=sim_state_step_callback()`` (MuJoCo envs).

Minari is an optional dependency (``pip install "minari[hdf5]"``; ``minari.DataCollector`` also needs
``"minari[create]"``); this module imports it only when called.

Examples:
    >>> import tempfile, torch
    >>> from c2l_rl import make_env
    >>> from c2l_rl.data.collection import collect_demonstrations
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
from __future__ import annotations

import contextlib
import datetime
import json
import os
import re
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Union

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from c2l_rl.envs.backends import BACKENDS
from c2l_rl.envs.backends.base import SimStateBackend, detect_engine
from c2l_rl.episodes import segment_episodes

if TYPE_CHECKING:
    from minari import MinariDataset

__all__ = [
    "CARD_FORMAT",
    "NoSimStateWarning",
    "SIM_STATE_SOURCES",
    "from_minari",
    "sim_state_step_callback",
    "to_minari",
]

#: Format tag of the ``"c2l_rl"`` entry :func:`to_minari` writes into the dataset's metadata.
CARD_FORMAT = "c2l_rl.minari/1"
#: Infos entries :func:`from_minari` reads ``sim_state`` from, first found wins.
SIM_STATE_SOURCES = ("sim_state", "state")

_CARD_KEY = "c2l_rl"
_MAX_SEED = 2**31 - 1
_DATASET_ID = re.compile(r"^(?:[-_\w][-_\w/]*[-_\w]+/)?[-_\w]+?-v\d+$")
_NATIVE = {
    ("observation",), ("action",), ("done",), ("terminated",), ("truncated",),
    ("next", "observation"), ("next", "reward"), ("next", "done"), ("next", "terminated"), ("next", "truncated"),
}
_ROOT_FLAGS = (("done",), ("terminated",), ("truncated",))
_OFFLINE_NOTE = (
    "Stage I, BC, ResiduIL and C2L* run on it offline; C2L and DoubIL need 'sim_state' to restore the simulator."
)

InfoPath = Union[str, tuple, Sequence]


class NoSimStateWarning(UserWarning):
    """The Minari dataset records no simulator state: the demonstrations have no ``sim_state``."""


@dataclass
class _Episode:
    """One episode in Minari's layout (arrays; ``infos`` a nested dict of ``[L + 1, ...]`` arrays)."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    infos: dict
    id: int

    def __len__(self) -> int:
        return int(self.actions.shape[0])


# ------------------------------------------------------------------------- helpers
def _import_minari():
    try:
        import minari
    except ImportError as err:
        raise ImportError(
            "Minari support needs the optional dependency minari with its HDF5 storage: "
            "pip install 'minari[hdf5]' (add 'minari[create]' for minari.DataCollector)."
        ) from err
    return minari


@contextlib.contextmanager
def _datasets_root(root) -> Iterator[None]:
    """Points Minari's local root (``MINARI_DATASETS_PATH``) at ``root`` for the duration (None: unchanged)."""
    if root is None:
        yield
        return
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(Path(root).expanduser())
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


def _as_path(key) -> tuple[str, ...]:
    path = (key,) if isinstance(key, str) else tuple(key)
    if not path or not all(isinstance(p, str) and p for p in path):
        raise ValueError(f"Keys must be non-empty strings or tuples of strings; got {key!r}.")
    return path


def _get_path(tree: Mapping | None, path: tuple[str, ...]):
    node: Any = tree
    for part in path:
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def _set_path(tree: dict, path: tuple[str, ...], value) -> None:
    for part in path[:-1]:
        tree = tree.setdefault(part, {})
    tree[path[-1]] = value


def _leaves(tree: Mapping, prefix: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], Any]]:
    for key in sorted(tree):
        value = tree[key]
        if isinstance(value, Mapping):
            yield from _leaves(value, (*prefix, key))
        else:
            yield (*prefix, key), value


def _key_name(path: tuple[str, ...]) -> str:
    return "/".join(path)


def _versions() -> dict:
    import importlib.metadata

    out = {}
    for package in ("c2l_rl", "torch", "torchrl", "tensordict", "gymnasium", "minari", "mujoco"):
        try:
            out[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            continue
    return out


# ------------------------------------------------------------------------- out
def _episodes_from_demonstrations(data: TensorDictBase) -> tuple[list[_Episode], list[dict], list[int]]:
    """Splits demonstrations into Minari-layout episodes; returns them, the card's infos layout and trajectory ids."""
    if not isinstance(data, TensorDictBase) or data.batch_dims not in (1, 2):
        raise ValueError(
            "data must be [N, T] demonstrations (or flat [M] steps with ('collector', 'traj_ids')) as a "
            f"TensorDict; got {type(data).__name__} with batch size {getattr(data, 'batch_size', None)}."
        )
    present = {_as_path(k) for k in data.keys(True, True)}
    required = [("observation",), ("action",), ("next", "observation"), ("next", "reward"),
                ("next", "terminated"), ("next", "truncated")]
    missing = [_key_name(k) for k in required if k not in present]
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
            raise ValueError(f"to_minari writes tensors only; {_key_name(key)!r} is a {type(value).__name__}.")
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
    names = sorted({k[1:] if k[0] == "next" else k for k in present - _NATIVE if k[0] != "collector"})
    for key in names:
        root = flat(key) if key in present else None
        nxt = flat(("next", *key)) if ("next", *key) in present else None
        if key in _ROOT_FLAGS and nxt is None and root is not None and not root[real].any():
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
                _set_path(ep_infos, key, np.concatenate([root[rows], tail]))
            if entry["next"] == "separate":
                _set_path(ep_infos, ("next", *key), np.concatenate([np.zeros_like(nxt[last]), nxt[rows]]))
        episodes.append(_Episode(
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
    keys = [_key_name(tuple(e["key"])) for e in layout]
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
    """Writes ``[N, T]`` demonstrations as a local Minari dataset (see the module docstring).

    Each episode of the data (one per row for collected demonstrations) becomes one Minari episode.
    Every per-step key other than observation, action, reward and the done flags is written to the
    infos; the card (Minari's ``description`` plus a ``"c2l_rl"`` metadata entry) records the env, the
    collection facts given in ``metadata`` (``expert``, ``confounding``, ``seed``, ...), versions and
    the infos layout :func:`from_minari` reads back.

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
    """
    minari = _import_minari()
    if not isinstance(dataset_id, str) or not _DATASET_ID.match(dataset_id):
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
    with _datasets_root(root):
        if get_dataset_path(dataset_id).exists():
            if not overwrite:
                raise ValueError(
                    f"A Minari dataset {dataset_id!r} exists in {get_dataset_path()}; pass overwrite=True to replace it."
                )
            minari.delete_dataset(dataset_id)
        with warnings.catch_warnings():
            # Minari warns about every card field left empty (author, permalink, eval env, ...).
            warnings.filterwarnings("ignore", message=r".*is set to None", category=UserWarning)
            warnings.filterwarnings("ignore", message=r"env_spec is None", category=UserWarning)
            dataset = minari.create_dataset_from_buffers(
                dataset_id, buffers, env=_gym_spec(env_name), description=f"{description}\n\n{facts}" if description else facts,
                author=author, author_email=author_email, code_permalink=code_permalink,
                algorithm_name=algorithm_name or "c2l_rl confounded expert", data_format="hdf5", **spaces,
            )
        dataset.storage.update_metadata({_CARD_KEY: card})
    return dataset


# ------------------------------------------------------------------------- in
def _episode_from_minari(episode) -> _Episode:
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
    return _Episode(arrays["observations"], arrays["actions"], np.asarray(episode.rewards),
                    np.asarray(episode.terminations, dtype=bool), np.asarray(episode.truncations, dtype=bool),
                    dict(episode.infos or {}), int(episode.id))


def _td_tree(td: TensorDictBase | None) -> dict:
    if td is None:
        return {}
    out: dict = {}
    for key in td.keys(True, True):
        value = td.get(key)
        if isinstance(value, torch.Tensor):
            _set_path(out, _as_path(key), value.detach().cpu().numpy())
    return out


def _episodes_from_replay(rb) -> list[_Episode]:
    """Episodes of a torchrl ``MinariExperienceReplay`` (flat with ``"episode"``, or ``split_trajs``)."""
    td = rb._storage._storage
    if td.batch_dims == 2:  # split_trajs: [N, T] zero-padded, "mask" at the root; rows may hold several episodes
        td = td[td["mask"].bool()]
    if td.batch_dims != 1 or td.shape[0] == 0:
        raise ValueError(f"The MinariExperienceReplay storage (batch size {tuple(td.batch_size)}) holds no flat steps.")
    if "episode" in td.keys():
        ids = td["episode"].reshape(-1)
        ends = torch.nonzero(ids[1:] != ids[:-1]).flatten() + 1
    else:
        ends = torch.nonzero(td["next", "done"].reshape(-1)[:-1]).flatten() + 1
    bounds = [0, *ends.tolist(), td.shape[0]]
    rows = [td[a:b] for a, b in zip(bounds[:-1], bounds[1:])]
    episodes = []
    for i, steps in enumerate(rows):
        last = steps[-1:]
        infos: dict = {}
        for name in ("info", "state"):  # torchrl's names of Minari's infos, and of a "state" entry
            root, nxt = steps.get(name, None), last.get(("next", name), None)
            if root is None or nxt is None:
                continue
            if isinstance(root, torch.Tensor):
                infos[name] = np.concatenate([root.numpy(), nxt.numpy()])
                continue
            tails = _td_tree(nxt)
            prefix = () if name == "info" else (name,)
            for path, value in _leaves(_td_tree(root)):
                tail = _get_path(tails, path)
                if tail is not None:
                    _set_path(infos, (*prefix, *path), np.concatenate([value, tail]))
        reward = steps["next", "reward"].numpy()
        episodes.append(_Episode(
            observations=np.concatenate([steps["observation"].numpy(), last["next", "observation"].numpy()]),
            actions=steps["action"].numpy(),
            rewards=reward[:, 0] if reward.ndim == 2 and reward.shape[1] == 1 else reward,
            terminations=steps["next", "terminated"].numpy().reshape(len(steps)),
            truncations=steps["next", "truncated"].numpy().reshape(len(steps)),
            infos=infos,
            id=int(steps["episode"][0]) if "episode" in steps.keys() else i,
        ))
    return episodes


def _open(dataset, root) -> tuple[list[_Episode], dict]:
    """Episodes and facts (id, card, description) of any accepted ``dataset`` argument."""
    try:
        from torchrl.data.datasets.minari_data import MinariExperienceReplay
    except ImportError:  # pragma: no cover - torchrl always ships it
        MinariExperienceReplay = ()
    if isinstance(dataset, MinariExperienceReplay):
        # The Minari dataset the buffer was built from is the source of truth: torchrl 0.14.1 fills its
        # memmap storage with zeros (it calls memmap_like, which copies no content, after filling).
        data_path = (getattr(dataset, "metadata", None) or {}).get("data_path")
        if data_path and (Path(data_path) / "metadata.json").exists():
            episodes, facts = _open(str(data_path), None)
            facts.update(source="torchrl.MinariExperienceReplay", dataset_id=dataset.dataset_id, read_from=str(data_path))
            return episodes, facts
        episodes = _episodes_from_replay(dataset)
        if not any(e.observations.any() or e.actions.any() for e in episodes):
            raise ValueError(
                f"The MinariExperienceReplay {dataset.dataset_id!r} holds only zeros (torchrl 0.14.1 writes its "
                "storage without content) and its source dataset is not on this machine; pass the local Minari "
                "dataset id or path to from_minari instead."
            )
        return episodes, {"source": "torchrl.MinariExperienceReplay", "dataset_id": dataset.dataset_id}
    minari = _import_minari()
    if isinstance(dataset, (str, os.PathLike)):
        path = Path(dataset).expanduser()
        data_dir = next((d for d in (path / "data", path) if (d / "metadata.json").is_file()), None)
        if data_dir is not None:
            with _unreadable_as_value_error(str(dataset), data_dir):
                dataset = minari.MinariDataset(data_dir)
        elif isinstance(dataset, str) and _DATASET_ID.match(dataset):
            with _datasets_root(root):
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
        facts = {"source": "minari", "dataset_id": dataset.id, "card": metadata.get(_CARD_KEY),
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


def _default_mapping(card, episodes: list[_Episode]) -> tuple[dict, str | None]:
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
    source = next((s for s in SIM_STATE_SOURCES if _get_path(episodes[0].infos, (s,)) is not None), None)
    if source is not None:
        mapping[("sim_state",)] = mapping[("next", "sim_state")] = ((source,),)
    return mapping, source


def _user_mapping(keys: Mapping) -> dict:
    if not isinstance(keys, Mapping):
        raise ValueError(f"keys must map output keys to infos entries, e.g. {{'sim_state': 'env_state'}}; got {keys!r}.")
    out = {}
    for key, source in keys.items():
        key = _as_path(key)
        if key in _NATIVE or key[0] == "collector" or key == ("next",):
            raise ValueError(f"keys cannot redefine {_key_name(key)!r}; it comes from the episode arrays.")
        if source is None:
            out[key] = None
        elif isinstance(source, str) or (isinstance(source, tuple) and all(isinstance(s, str) for s in source)):
            out[key] = (_as_path(source),)
        elif isinstance(source, Sequence) and source:
            out[key] = tuple(_as_path(s) for s in source)
        else:
            raise ValueError(f"keys[{key!r}] must be an infos entry (str or tuple), a list of them, or None; got {source!r}.")
    return out


def _info_value(episode: _Episode, sources: tuple[tuple[str, ...], ...], out_key) -> np.ndarray:
    parts = []
    for path in sources:
        value = _get_path(episode.infos, path)
        if value is None:
            present = [_key_name(p) for p, _ in _leaves(episode.infos)]
            raise ValueError(
                f"Episode {episode.id} has no infos entry {_key_name(path)!r} for {_key_name(out_key)!r}; "
                f"its infos are {present or 'empty'}."
            )
        leaves = [v for _, v in _leaves(value)] if isinstance(value, Mapping) else [value]
        for leaf in leaves:
            leaf = np.asarray(leaf)
            if leaf.shape[:1] != (len(episode) + 1,):
                raise ValueError(
                    f"Infos entry {_key_name(path)!r} of episode {episode.id} has {leaf.shape[0] if leaf.ndim else 0} "
                    f"entries; Minari infos hold one per observation ({len(episode) + 1})."
                )
            if not (np.issubdtype(leaf.dtype, np.number) or leaf.dtype == bool):
                raise ValueError(f"Infos entry {_key_name(path)!r} is not numeric (dtype {leaf.dtype}).")
            parts.append(leaf if len(sources) == 1 and len(leaves) == 1 else leaf.reshape(leaf.shape[0], -1))
    return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=-1)


def _assemble(episodes: list[_Episode], mapping: dict, traj_ids: list[int], horizon: int = 0) -> TensorDict:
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
                f"{_key_name(key)!r} has shape {tuple(value.shape[1:])} in episode {episodes[e].id} but "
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
    for flag in _ROOT_FLAGS:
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
    """Reads a local Minari dataset as ``[N, T]`` demonstrations (see the module docstring). Never downloads.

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
        source = None if sim is None else ",".join(_key_name(p) for p in sim)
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
    unused = sorted({_key_name(p) for p, _ in _leaves(episodes[0].infos)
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


# ------------------------------------------------------------------------- collection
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
    minari = _import_minari()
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
