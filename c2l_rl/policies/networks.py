"""Policy networks: an MLP (or one affine layer) from observation to action, as a TensorDictModule.

Examples:
    >>> from c2l_rl.policies.networks import make_actor
    >>> actor = make_actor(3, 2, {"hidden_sizes": [16]})
    >>> actor.in_keys, actor.out_keys
    (['observation'], ['action'])
"""
from __future__ import annotations

from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP

__all__ = ["ACTIVATIONS", "make_actor", "make_network"]

#: The activations of the MLPs, by config name.
ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}


def make_network(in_dim: int, out_dim: int, hidden_sizes: list[int], activation: str = "relu") -> nn.Module:
    """An MLP, or a single affine layer when ``hidden_sizes`` is empty (the linear policy class)."""
    if not hidden_sizes:
        return nn.Linear(in_dim, out_dim)
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}.")
    return MLP(in_features=in_dim, out_features=out_dim, num_cells=list(hidden_sizes),
               activation_class=ACTIVATIONS[activation])


def make_actor(obs_dim: int, action_dim: int, cfg: dict) -> TensorDictModule:
    """Deterministic actor ``observation -> action`` (regresses the commanded action)."""
    net = make_network(obs_dim, action_dim, cfg.get("hidden_sizes", []), cfg.get("activation", "relu"))
    return TensorDictModule(net, in_keys=["observation"], out_keys=["action"])
