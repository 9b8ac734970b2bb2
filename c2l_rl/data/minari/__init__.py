"""Minari datasets in and out: :func:`from_minari` reads one as ``[N, T]`` demonstrations, :func:`to_minari` writes one.

`Minari <https://minari.farama.org>`_ is the standard offline-RL dataset format (D4RL's successor). One concept a
module: :mod:`.read` (:func:`from_minari`), :mod:`.write` (:func:`to_minari`), :mod:`.replay` (torchrl's
``MinariExperienceReplay``), :mod:`.callback` (:func:`sim_state_step_callback`: ``sim_state`` recorded by
``minari.DataCollector``), :mod:`.episode` (the layout reader and writer share), :mod:`.tree` (nested infos) and
:mod:`.library` (Minari is an optional dependency, ``pip install "minari[hdf5]"``, imported only when called).
"""
from __future__ import annotations

from c2l_rl.data.minari.callback import sim_state_step_callback
from c2l_rl.data.minari.episode import CARD_FORMAT
from c2l_rl.data.minari.read import SIM_STATE_SOURCES, NoSimStateWarning, from_minari
from c2l_rl.data.minari.write import to_minari

__all__ = [
    "CARD_FORMAT",
    "NoSimStateWarning",
    "SIM_STATE_SOURCES",
    "from_minari",
    "sim_state_step_callback",
    "to_minari",
]
