"""Saving a trained policy with what it was trained for, and loading it back without retraining.

A saved policy is one ``torch.save`` file: the actor's weights, its architecture (observation and action
sizes, hidden sizes, activation, history length), and the facts a user needs to use it later: the method,
the env and the instrument's lag it was trained with, plus any JSON metadata (e.g. the training config).
:func:`load_policy` rebuilds the same network (plain or history actor) and returns it with those facts.

Examples:
    >>> import tempfile, pathlib, torch
    >>> from tensordict import TensorDict
    >>> from c2l_rl.policies.networks import make_actor
    >>> from c2l_rl.policies.saving import load_policy, save_policy
    >>> actor = make_actor(3, 2, {"hidden_sizes": [8], "activation": "tanh"})
    >>> tmp = tempfile.TemporaryDirectory()
    >>> path = save_policy(actor, pathlib.Path(tmp.name) / "c2l_star.pt", method="c2l_star", env_name="Linear", lag=2)
    >>> saved = load_policy(path)
    >>> saved.method, saved.env_name, saved.lag, saved.architecture["hidden_sizes"]
    ('c2l_star', 'Linear', 2, [8])
    >>> obs = TensorDict(observation=torch.randn(4, 3), batch_size=[4])
    >>> torch.equal(saved.actor(obs.clone())["action"], actor(obs.clone())["action"])
    True
    >>> tmp.cleanup()
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn

from c2l_rl._io import torch_save_atomic
from c2l_rl.policies.history import HistoryPolicy, make_history_actor
from c2l_rl.policies.networks import ACTIVATIONS

__all__ = ["POLICY_FORMAT", "SavedPolicy", "load_policy", "policy_architecture", "save_policy"]

#: The ``format`` tag of a saved policy file.
POLICY_FORMAT = "c2l_rl.policy/1"


@dataclass
class SavedPolicy:
    """A loaded policy: the rebuilt actor (eval mode) and what it was trained for.

    Attributes:
        actor: ``"observation" -> "action"`` (a :class:`~c2l_rl.policies.HistoryPolicy` for history > 1).
        method, env_name, lag: as given to :func:`save_policy` (``None`` where not given).
        architecture: ``obs_dim``, ``action_dim``, ``hidden_sizes``, ``activation``, ``history``.
        metadata: the JSON metadata saved with it.
    """

    actor: TensorDictModuleBase
    method: str | None
    env_name: str | None
    lag: int | None
    architecture: dict[str, Any]
    metadata: dict[str, Any] = field(default_factory=dict)


def _network(actor: TensorDictModuleBase) -> tuple[nn.Module, int]:
    if isinstance(actor, HistoryPolicy):
        return actor.actor.module, actor.history
    if isinstance(actor, TensorDictModule):
        return actor.module, 1
    raise ValueError(
        f"save_policy saves the actors c2l_rl trains (TensorDictModule or HistoryPolicy), got {type(actor).__name__}."
    )


def policy_architecture(actor: TensorDictModuleBase) -> dict[str, Any]:
    """The architecture of an actor built by ``make_actor`` / ``make_history_actor``, read off its layers.

    Raises:
        ValueError: for an actor of another shape (its network is then not rebuilt exactly).
    """
    net, history = _network(actor)
    linears = [m for m in net.modules() if isinstance(m, nn.Linear)]
    if not linears:
        raise ValueError("The actor has no linear layer: save_policy saves c2l_rl's MLP and linear actors.")
    names = [name for name, cls in ACTIVATIONS.items() if any(isinstance(m, cls) for m in net.modules())]
    if len(linears) > 1 and len(names) != 1:
        raise ValueError(f"Cannot tell the actor's activation (found {names or 'none'}); expected one of "
                         f"{sorted(ACTIVATIONS)}.")
    in_features = linears[0].in_features
    if in_features % history:
        raise ValueError(f"The actor reads {in_features} inputs, not a multiple of its history {history}.")
    architecture = {
        "obs_dim": in_features // history,
        "action_dim": linears[-1].out_features,
        "hidden_sizes": [layer.out_features for layer in linears[:-1]],
        "activation": names[0] if names else "relu",
        "history": history,
    }
    rebuilt = _build(architecture)
    expected = {k: tuple(v.shape) for k, v in rebuilt.state_dict().items()}
    if expected != {k: tuple(v.shape) for k, v in actor.state_dict().items()}:
        raise ValueError("The actor is not one that make_actor / make_history_actor builds, so load_policy could "
                         "not rebuild it; save its state_dict yourself.")
    return architecture


def _build(architecture: dict[str, Any]) -> TensorDictModuleBase:
    cfg = {"hidden_sizes": list(architecture["hidden_sizes"]), "activation": architecture["activation"]}
    return make_history_actor(architecture["obs_dim"], architecture["action_dim"], architecture["history"], cfg)


def save_policy(actor: TensorDictModuleBase, path: str | os.PathLike, *, method: str | None = None,
                env_name: str | None = None, lag: int | None = None,
                metadata: dict[str, Any] | None = None) -> Path:
    """Writes ``actor`` (weights and architecture) with what it was trained for to ``path``; returns the path.

    Args:
        actor: an actor of ``train_policy`` / ``train_policies`` (``make_actor`` or ``make_history_actor``).
        path: the file to write (atomically; parent folders are created).
        method, env_name, lag: the method, env and instrument lag it was trained with.
        metadata: JSON-serialisable extras, e.g. the training config and the data's description.

    Raises:
        ValueError: for an actor :func:`load_policy` could not rebuild, a negative ``lag``, or metadata that is
            not JSON.
    """
    architecture = policy_architecture(actor)
    if lag is not None and (isinstance(lag, bool) or not isinstance(lag, int) or lag < 0):
        raise ValueError(f"lag must be an integer >= 0 or None, got {lag!r}.")
    metadata = dict(metadata or {})
    try:
        json.dumps(metadata, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise ValueError(f"metadata must be JSON-serialisable: {err}") from None
    record = {
        "format": POLICY_FORMAT,
        "state_dict": {k: v.detach().cpu().clone() for k, v in actor.state_dict().items()},
        "architecture": architecture,
        "method": method,
        "env_name": env_name,
        "lag": lag,
        "metadata": json.loads(json.dumps(metadata)),
    }
    return torch_save_atomic(record, Path(path))


def load_policy(path: str | os.PathLike) -> SavedPolicy:
    """The policy :func:`save_policy` wrote to ``path``, rebuilt in eval mode with frozen weights.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: for a file that is not a saved c2l_rl policy.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"No saved policy at {path}.")
    try:
        record = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for a foreign or damaged file
        raise ValueError(f"{path} is not a saved c2l_rl policy (torch.load failed: {err}).") from None
    if not isinstance(record, dict) or record.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path} is not a saved c2l_rl policy (no format {POLICY_FORMAT!r}); it may be a bare "
                         "state_dict: build the actor and call load_state_dict on it.")
    actor = _build(record["architecture"])
    actor.load_state_dict(record["state_dict"])
    for parameter in actor.parameters():
        parameter.requires_grad_(False)
    return SavedPolicy(actor.eval(), record["method"], record["env_name"], record["lag"],
                       dict(record["architecture"]), dict(record["metadata"]))
