"""One Minari episode's arrays (:class:`MinariEpisode`) and the conventions the reader and the writer share.

An episode of ``L`` steps holds ``observations`` (``L + 1``: the reset observation, then one per step),
``actions``, ``rewards``, ``terminations``, ``truncations`` (``L`` each) and ``infos``, a nested dict of arrays
of ``L + 1`` entries (the reset info, then the info of each step). The constants name the dataset card's
format and metadata key, the valid dataset ids, and the keys that come from the episode arrays, not the infos.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

#: Format tag of the ``"c2l_rl"`` entry :func:`~c2l_rl.data.minari.to_minari` writes into the dataset's metadata.
CARD_FORMAT = "c2l_rl.minari/1"
#: The dataset's metadata entry that holds the card.
CARD_KEY = "c2l_rl"
#: A Minari dataset id: ``(namespace/)name-v<version>``.
DATASET_ID = re.compile(r"^(?:[-_\w][-_\w/]*[-_\w]+/)?[-_\w]+?-v\d+$")
#: The keys that come from the episode arrays (observations, actions, rewards, done flags), never from the infos.
NATIVE_KEYS = {
    ("observation",), ("action",), ("done",), ("terminated",), ("truncated",),
    ("next", "observation"), ("next", "reward"), ("next", "done"), ("next", "terminated"), ("next", "truncated"),
}
#: The root done flags: the writer leaves one out of the infos where it is all False, the reader adds it as zeros.
ROOT_FLAGS = (("done",), ("terminated",), ("truncated",))


@dataclass
class MinariEpisode:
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
