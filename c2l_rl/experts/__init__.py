"""Expert policies shipped with the package, and their evaluation records.

Each gym env's expert is a SAC actor trained by ``recipes/train_expert.py``. Only the
actor MLP is shipped (``weights/<EnvName>.pt``, a float32 ``state_dict``), with
``weights/<EnvName>.json`` holding its architecture, how it was trained and its
evaluation record (``J_expert`` and ``J_random``: mean ± std of the undiscounted
return over seeded episodes, used to normalise returns). The loaded expert is
deterministic: the tanh-squashed mean of the SAC policy, scaled to the action bounds.
The ``Linear`` env's expert is its exact LQR controller.

Examples:
    >>> from c2l_rl.experts import load_expert
    >>> from c2l_rl import make_env
    >>> env = make_env("Linear", seed=0)
    >>> expert = load_expert("Linear")
    >>> td = env.rollout(5, expert)
    >>> td["action"].shape
    torch.Size([5, 2])
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP

__all__ = [
    "ACTIVATIONS",
    "SquashedMeanPolicy",
    "WEIGHTS_DIR",
    "build_actor_mlp",
    "clone_actor_mlp_state",
    "expert_record",
    "load_expert",
    "shipped_experts",
]

#: Folder of the shipped weights and records.
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"

#: Activation names accepted in an architecture record.
ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "silu": nn.SiLU}

_GYM_ENVS = ("LunarLanderContinuous", "HalfCheetahBullet", "AntBullet")


def build_actor_mlp(obs_dim: int, action_dim: int, hidden_sizes: Sequence[int], activation: str = "relu") -> MLP:
    """The actor MLP of the SAC experts: ``obs_dim`` → ``2 * action_dim`` (loc, pre-softplus scale).

    Training (``recipes/train_expert.py``) and loading share this function, so the shipped
    ``state_dict`` always matches the architecture written in the JSON record.

    Examples:
        >>> mlp = build_actor_mlp(8, 2, [64, 64])
        >>> mlp(torch.zeros(3, 8)).shape
        torch.Size([3, 4])
    """
    if obs_dim < 1 or action_dim < 1:
        raise ValueError(f"obs_dim and action_dim must be >= 1, got {obs_dim} and {action_dim}.")
    hidden_sizes = [int(h) for h in hidden_sizes]
    if not hidden_sizes or min(hidden_sizes) < 1:
        raise ValueError(f"hidden_sizes must be a non-empty list of positive ints, got {hidden_sizes}.")
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}.")
    return MLP(
        in_features=obs_dim,
        out_features=2 * action_dim,
        num_cells=hidden_sizes,
        activation_class=ACTIVATIONS[activation],
    )


class SquashedMeanPolicy(nn.Module):
    """Deterministic action of a tanh-Gaussian actor: ``low + (high - low) * (tanh(loc) + 1) / 2``.

    This is TorchRL's ``TanhNormal`` deterministic sample (``tanh_loc=False``) for the
    ``loc`` half of the actor MLP's output.

    Args:
        mlp: module mapping observations to ``2 * action_dim`` outputs (loc first).
        low, high: action bounds, shape ``[action_dim]``.

    Examples:
        >>> policy = SquashedMeanPolicy(build_actor_mlp(3, 2, [8]), low=-torch.ones(2), high=torch.ones(2))
        >>> bool(policy(torch.randn(4, 3)).abs().max() <= 1)
        True
    """

    def __init__(self, mlp: nn.Module, *, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        low = torch.as_tensor(low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(high, dtype=torch.float32).reshape(-1)
        if low.shape != high.shape or not bool((high > low).all()):
            raise ValueError(f"Action bounds must have the same shape and high > low; got low={low}, high={high}.")
        self.mlp = mlp
        self.action_dim = low.numel()
        self.register_buffer("low", low)
        self.register_buffer("high", high)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        loc = self.mlp(observation)[..., : self.action_dim]
        return self.low + (self.high - self.low) * (torch.tanh(loc) + 1) / 2


def shipped_experts() -> list[str]:
    """Names of the gym envs whose expert weights and record are shipped."""
    return [name for name in _GYM_ENVS if (WEIGHTS_DIR / f"{name}.pt").exists() and (WEIGHTS_DIR / f"{name}.json").exists()]


def _paths(env_name: str) -> tuple[Path, Path]:
    if env_name not in _GYM_ENVS:
        raise ValueError(f"No trained expert for {env_name!r}; trained experts exist for {', '.join(_GYM_ENVS)} "
                         "(and 'Linear' has its LQR expert).")
    weights, record = WEIGHTS_DIR / f"{env_name}.pt", WEIGHTS_DIR / f"{env_name}.json"
    if not weights.exists() or not record.exists():
        raise FileNotFoundError(
            f"The {env_name} expert is not shipped: expected {weights} and {record}. Train it with "
            f"`python recipes/train_expert.py --env {env_name}` and export it with `--export`."
        )
    return weights, record


def expert_record(env_name: str) -> dict[str, Any]:
    """The JSON record of a shipped expert: architecture, training and evaluation figures.

    Keys include ``architecture`` (``obs_dim``, ``action_dim``, ``hidden_sizes``,
    ``activation``, ``action_low``, ``action_high``), ``training`` (``frames``, ``updates``,
    ``wall_time_s``, ``command``) and, once ``recipes/evaluate_expert.py --write`` has run,
    ``J_expert`` and ``J_random`` (``{"mean", "std", "episodes", "seeds", ...}``).

    Examples:
        >>> rec = expert_record("LunarLanderContinuous")  # doctest: +SKIP
        >>> rec["J_expert"]["mean"] > rec["J_random"]["mean"]  # doctest: +SKIP
        True
    """
    _, record = _paths(env_name)
    with open(record) as f:
        return json.load(f)


def load_expert(env_name: str, **env_kwargs) -> TensorDictModule:
    """The deterministic expert of a benchmark env as a TensorDict actor (``"observation"`` → ``"action"``).

    Args:
        env_name: one of ``"LunarLanderContinuous"``, ``"HalfCheetahBullet"``, ``"AntBullet"``, ``"Linear"``.
        **env_kwargs: for ``"Linear"`` only, the kwargs of :class:`~c2l_rl.envs.linear.LinearSystemEnv`
            (``state_dim``, ``A``, ``B``, ``action_cost``...): the expert is that system's LQR controller.

    Returns:
        A :class:`~tensordict.nn.TensorDictModule` in eval mode with frozen parameters, usable in
        ``env.rollout(n, expert)`` of a :func:`c2l_rl.make_env` env (also inside further transforms)
        and on batched observations.

    Examples:
        >>> expert = load_expert("Linear", state_dim=4, action_dim=1)
        >>> from tensordict import TensorDict
        >>> expert(TensorDict(observation=torch.zeros(2, 4), batch_size=[2]))["action"].shape
        torch.Size([2, 1])
    """
    if env_name == "Linear":
        from c2l_rl.envs.linear import LinearSystemEnv

        env_kwargs = dict(env_kwargs)
        env_kwargs.setdefault("seed", 0)  # the gain does not depend on the episode seed
        return LinearSystemEnv(**env_kwargs).expert_policy().eval()
    if env_kwargs:
        raise ValueError(f"env kwargs are only accepted for 'Linear'; got {sorted(env_kwargs)} for {env_name!r}.")
    weights, _ = _paths(env_name)
    arch = expert_record(env_name)["architecture"]
    mlp = build_actor_mlp(arch["obs_dim"], arch["action_dim"], arch["hidden_sizes"], arch["activation"])
    state_dict = torch.load(weights, map_location="cpu", weights_only=True)
    mlp.load_state_dict(state_dict)
    policy = SquashedMeanPolicy(
        mlp, low=torch.tensor(arch["action_low"]), high=torch.tensor(arch["action_high"])
    )
    for p in policy.parameters():
        p.requires_grad_(False)
    return TensorDictModule(policy, in_keys=["observation"], out_keys=["action"]).eval()


def clone_actor_mlp_state(mlp: nn.Module) -> dict[str, torch.Tensor]:
    """A detached float32 CPU copy of an actor MLP's ``state_dict`` (what is shipped)."""
    return {k: v.detach().to("cpu", torch.float32).clone() for k, v in mlp.state_dict().items()}
