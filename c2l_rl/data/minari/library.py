"""Minari, an optional dependency: imported only when called (with an install hint), its local root set per call.

``pip install "minari[hdf5]"``; ``minari.DataCollector`` also needs ``"minari[create]"``.
"""
from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path


def import_minari():
    try:
        import minari
    except ImportError as err:
        raise ImportError(
            "Minari support needs the optional dependency minari with its HDF5 storage: "
            "pip install 'minari[hdf5]' (add 'minari[create]' for minari.DataCollector)."
        ) from err
    return minari


@contextlib.contextmanager
def datasets_root(root) -> Iterator[None]:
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
