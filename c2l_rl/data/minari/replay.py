"""torchrl's ``MinariExperienceReplay`` as a source of Minari episodes, around torchrl 0.14.1's empty storage.

torchrl 0.14.1 fills the buffer's memmap storage with zeros (it calls ``memmap_like``, which copies no content,
after filling), so :func:`~c2l_rl.data.minari.from_minari` reads the Minari dataset the buffer was built from
where that is on this machine (``load_from_local_minari=True``: :func:`replay_source`), and the buffer's own
storage only otherwise (:func:`episodes_from_replay`, which refuses a storage of zeros).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase

from c2l_rl.data.minari.episode import MinariEpisode
from c2l_rl.data.minari.tree import as_path, get_path, set_path, tree_leaves


def is_replay_buffer(dataset) -> bool:
    """Whether ``dataset`` is a torchrl ``MinariExperienceReplay``."""
    try:
        from torchrl.data.datasets.minari_data import MinariExperienceReplay
    except ImportError:  # pragma: no cover - torchrl always ships it
        return False
    return isinstance(dataset, MinariExperienceReplay)


def replay_source(rb) -> str | None:
    """The folder of the local Minari dataset the buffer was built from; None where it is not on this machine."""
    data_path = (getattr(rb, "metadata", None) or {}).get("data_path")
    if data_path and (Path(data_path) / "metadata.json").exists():
        return str(data_path)
    return None


def episodes_from_replay(rb) -> list[MinariEpisode]:
    """Episodes of the buffer's own storage; a ``ValueError`` where it holds only zeros (see the module docstring)."""
    episodes = _episodes_from_storage(rb)
    if not any(e.observations.any() or e.actions.any() for e in episodes):
        raise ValueError(
            f"The MinariExperienceReplay {rb.dataset_id!r} holds only zeros (torchrl 0.14.1 writes its "
            "storage without content) and its source dataset is not on this machine; pass the local Minari "
            "dataset id or path to from_minari instead."
        )
    return episodes


def tensordict_tree(td: TensorDictBase | None) -> dict:
    if td is None:
        return {}
    out: dict = {}
    for key in td.keys(True, True):
        value = td.get(key)
        if isinstance(value, torch.Tensor):
            set_path(out, as_path(key), value.detach().cpu().numpy())
    return out


def _episodes_from_storage(rb) -> list[MinariEpisode]:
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
            tails = tensordict_tree(nxt)
            prefix = () if name == "info" else (name,)
            for path, value in tree_leaves(tensordict_tree(root)):
                tail = get_path(tails, path)
                if tail is not None:
                    set_path(infos, (*prefix, *path), np.concatenate([value, tail]))
        reward = steps["next", "reward"].numpy()
        episodes.append(MinariEpisode(
            observations=np.concatenate([steps["observation"].numpy(), last["next", "observation"].numpy()]),
            actions=steps["action"].numpy(),
            rewards=reward[:, 0] if reward.ndim == 2 and reward.shape[1] == 1 else reward,
            terminations=steps["next", "terminated"].numpy().reshape(len(steps)),
            truncations=steps["next", "truncated"].numpy().reshape(len(steps)),
            infos=infos,
            id=int(steps["episode"][0]) if "episode" in steps.keys() else i,
        ))
    return episodes
