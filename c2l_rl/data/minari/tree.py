"""Nested dicts addressed by tuple paths: Minari's ``infos`` (trees of arrays), TensorDict keys as ``("next", "x")``."""
from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any


def as_path(key) -> tuple[str, ...]:
    path = (key,) if isinstance(key, str) else tuple(key)
    if not path or not all(isinstance(p, str) and p for p in path):
        raise ValueError(f"Keys must be non-empty strings or tuples of strings; got {key!r}.")
    return path


def get_path(tree: Mapping | None, path: tuple[str, ...]):
    node: Any = tree
    for part in path:
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def set_path(tree: dict, path: tuple[str, ...], value) -> None:
    for part in path[:-1]:
        tree = tree.setdefault(part, {})
    tree[path[-1]] = value


def tree_leaves(tree: Mapping, prefix: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], Any]]:
    for key in sorted(tree):
        value = tree[key]
        if isinstance(value, Mapping):
            yield from tree_leaves(value, (*prefix, key))
        else:
            yield (*prefix, key), value


def key_name(path: tuple[str, ...]) -> str:
    return "/".join(path)
