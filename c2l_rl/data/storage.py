"""Saving and loading demonstrations: a memory-mapped TensorDict directory plus a metadata JSON, or Minari.

``save_demonstrations(data, path)`` writes ``data`` (the layout of :mod:`c2l_rl.data.layout`) with
``TensorDict.memmap`` and ``c2l_demonstrations.json`` (shape, keys, versions and your metadata) next to
it; the directory appears complete or not at all (it is written under a temporary name and renamed).
``load_demonstrations(path)`` maps it back, bit for bit. ``format="minari"`` writes a local Minari
dataset instead (:func:`c2l_rl.data.minari.to_minari`; read it back with
:func:`c2l_rl.data.minari.from_minari`).

Examples:
    >>> import tempfile
    >>> from c2l_rl.data.collection import collect_demonstrations
    >>> from c2l_rl.data.storage import load_demonstration_metadata, load_demonstrations, save_demonstrations
    >>> from c2l_rl.envs.linear import LinearSystemEnv
    >>> data = collect_demonstrations("Linear", LinearSystemEnv().expert_policy(), 2, max_steps=5, seed=0,
    ...                               confounding={})
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     path = save_demonstrations(data, f"{tmp}/demos", metadata={"env": "Linear"})
    ...     same = bool((load_demonstrations(path) == data).all())
    ...     env = load_demonstration_metadata(path)["env"]
    >>> same, env
    (True, 'Linear')
"""
from __future__ import annotations

import datetime
import json
import os
import shutil
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium
import numpy
import tensordict
import torch
import torchrl
from tensordict import TensorDict, TensorDictBase

from c2l_rl._version import __version__
from c2l_rl._io import write_json_atomic
from c2l_rl.data.layout import MASK_KEY, check_demonstrations
from c2l_rl.data.minari import to_minari

__all__ = [
    "FORMATS",
    "METADATA_FILE",
    "check_destination",
    "load_demonstration_metadata",
    "load_demonstrations",
    "save_demonstrations",
]

#: Name of the metadata file written next to the memmap tensors.
METADATA_FILE = "c2l_demonstrations.json"
#: The formats :func:`save_demonstrations` writes.
FORMATS = ("memmap", "minari")
_FORMAT_TAG = "c2l_rl.demonstrations/1"


def _versions() -> dict:
    return {
        "c2l_rl": __version__,
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "gymnasium": gymnasium.__version__,
        "numpy": numpy.__version__,
    }


def check_destination(path: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """``path`` as a ``Path`` if :func:`save_demonstrations` may write there, else a ``ValueError``.

    A new path is fine; an existing one needs ``overwrite`` and must be a demonstrations directory (nothing
    else is ever deleted). Call it before collecting, so a bad destination fails before the work.

    Examples:
        >>> import tempfile
        >>> root = tempfile.TemporaryDirectory()
        >>> check_destination(Path(root.name) / "new").name
        'new'
        >>> check_destination(root.name, overwrite=True)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: ... exists and is not a demonstrations directory; refusing to delete it.
        >>> root.cleanup()
    """
    path = Path(path)
    if path.exists():
        if not overwrite:
            raise ValueError(f"{path} exists; pass overwrite=True to replace it.")
        if not (path / METADATA_FILE).exists():
            raise ValueError(f"{path} exists and is not a demonstrations directory; refusing to delete it.")
    return path


def save_demonstrations(
    data: TensorDictBase,
    path: str | os.PathLike,
    *,
    format: str = "memmap",
    metadata: Mapping | None = None,
    overwrite: bool = False,
    **minari_kwargs: Any,
):
    """Saves a dataset as a memmap TensorDict directory plus ``c2l_demonstrations.json``, or as Minari.

    Args:
        data: a ``[N, T]`` dataset from :func:`~c2l_rl.data.collection.collect_demonstrations`.
        path: the directory to create (``format="memmap"``), or the Minari dataset id
            (``format="minari"``, e.g. ``"c2l/halfcheetah-tcn3-v0"``).

    Keyword Args:
        format: ``"memmap"`` (default) or ``"minari"``.
        metadata: JSON-serialisable facts to record (env name, confounding
            arguments, seed, ...); versions, shape and keys are added.
        overwrite: replace an existing dataset at ``path``.
        **minari_kwargs: with ``format="minari"``, the further arguments of
            :func:`c2l_rl.data.minari.to_minari` (``env_name``, ``root``, ``description``, ...).

    Returns:
        the directory (memmap), or the written ``minari.MinariDataset``.

    Raises:
        ValueError: for data without the required keys, metadata that is not
            JSON-serialisable, an existing ``path`` without ``overwrite``, a path that
            exists but is not a demonstrations directory, or an unknown format.
    """
    if format not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}; got {format!r}.")
    check_demonstrations(data)
    if format == "minari":
        return to_minari(data, path, metadata=metadata, overwrite=overwrite, **minari_kwargs)
    if minari_kwargs:
        raise ValueError(f"{sorted(minari_kwargs)} are arguments of format='minari', not of the memmap format.")
    path = Path(path)
    meta = dict(metadata or {})
    try:
        json.dumps(meta, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise ValueError(f"metadata must be JSON-serialisable (no NaN/inf): {err}") from None
    check_destination(path, overwrite=overwrite)
    record = {
        "format": _FORMAT_TAG,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "shape": list(data.shape),
        "num_steps": int(data.get(MASK_KEY).sum()),
        "keys": sorted(".".join(k) if isinstance(k, tuple) else k for k in data.keys(True, True)),
        "versions": _versions(),
        **meta,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tag = uuid.uuid4().hex[:12]
    staging = path.with_name(f".{path.name}.writing-{tag}")
    try:
        data.memmap(staging, copy_existing=True)  # a loaded (memory-mapped) dataset saved elsewhere
        write_json_atomic(staging / METADATA_FILE, record, indent=2)
        if path.exists():
            retired = path.with_name(f".{path.name}.replaced-{tag}")
            os.replace(path, retired)
            os.replace(staging, path)
            shutil.rmtree(retired)
        else:
            os.replace(staging, path)
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    return path


def _check_dataset_dir(path: str | os.PathLike) -> Path:
    path = Path(path)
    if not (path / METADATA_FILE).exists():
        raise ValueError(
            f"{path} is not a demonstrations directory (no {METADATA_FILE}); write one with save_demonstrations."
        )
    return path


def load_demonstrations(path: str | os.PathLike) -> TensorDict:
    """Loads a dataset saved by :func:`save_demonstrations` (memory-mapped; ``.clone()`` copies it to RAM).

    The returned TensorDict is unlocked: new keys (e.g. the IV annotations) can be added.

    Raises:
        ValueError: when ``path`` holds no saved dataset.
    """
    path = _check_dataset_dir(path)
    data = TensorDict.load_memmap(path)
    if data.is_locked:
        data.unlock_()
    return data


def load_demonstration_metadata(path: str | os.PathLike) -> dict:
    """The metadata JSON written by :func:`save_demonstrations`.

    Raises:
        ValueError: when ``path`` holds no saved dataset.
    """
    return json.loads((_check_dataset_dir(path) / METADATA_FILE).read_text())
