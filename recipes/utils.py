"""Helpers shared by the imitation recipes (``imitate.py``, ``c2l.py``, the sweeps).

Everything here is plain TorchRL: actors are ``TensorDictModule``s, data goes through a
``TensorDictReplayBuffer``, losses are ``LossModule``s with ``loss_*`` outputs, logs go to a
torchrl logger. The recipes keep their main loop readable by calling these.
"""
from __future__ import annotations

import argparse
import copy
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import torch
import yaml
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.modules import MLP
from tqdm import tqdm

CONFIG_DIR = Path(__file__).resolve().parent / "config"

METHODS = ("bc", "doubil", "residuil", "c2l", "c2l_star")


# ----------------------------------------------------------------------------- config
def load_config(name: str, argv: list[str] | None = None, *, description: str = "") -> dict:
    """Reads ``config/<name>.yaml`` and lets every top-level key be overridden from the CLI.

    A key ``num_trajectories`` becomes the flag ``--num-trajectories``; lists take several
    values (``--methods bc c2l``); nested sections are overridden with ``--set section.key=value``.
    """
    cfg = read_config(name)
    parser = argparse.ArgumentParser(description=description or f"recipes/{name}.py")
    for key, value in cfg.items():
        if isinstance(value, dict):
            continue
        flag = "--" + key.replace("_", "-")
        if isinstance(value, bool):
            parser.add_argument(flag, type=_parse_bool, default=value, metavar="BOOL")
        elif isinstance(value, list):
            kind = type(value[0]) if value else str
            parser.add_argument(flag, type=kind, nargs="+", default=value)
        elif value is None:
            parser.add_argument(flag, type=_parse_none_or_value, default=None)
        else:
            parser.add_argument(flag, type=type(value), default=value)
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a nested config entry, e.g. --set train.steps=2000")
    args = parser.parse_args(argv)
    overrides = vars(args).pop("set")
    cfg.update({k: v for k, v in vars(args).items()})
    for item in overrides:
        path, _, raw = item.partition("=")
        if not raw:
            parser.error(f"--set expects SECTION.KEY=VALUE, got {item!r}")
        node = cfg
        *parents, leaf = path.split(".")
        for p in parents:
            if not isinstance(node.get(p), dict):
                parser.error(f"--set {item!r}: no config section {p!r}")
            node = node[p]
        if leaf not in node:
            parser.error(f"--set {item!r}: unknown key {leaf!r} (known: {sorted(node)})")
        node[leaf] = yaml.safe_load(raw)
    return cfg


def read_config(name: str) -> dict:
    """``config/<name>.yaml``; a top-level ``inherit: <base>`` starts from ``config/<base>.yaml``."""
    with open(CONFIG_DIR / f"{name}.yaml") as f:
        cfg = yaml.safe_load(f) or {}
    base = cfg.pop("inherit", None)
    if base is None:
        return cfg
    merged = read_config(base)
    for key, value in cfg.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return merged


def _parse_bool(text: str) -> bool:
    lowered = text.lower()
    if lowered in {"1", "true", "yes", "on"}:
        return True
    if lowered in {"0", "false", "no", "off"}:
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean, got {text!r}")


def _parse_none_or_value(text: str):
    return None if text.lower() in {"none", "null"} else yaml.safe_load(text)


# ----------------------------------------------------------------------------- networks
def make_network(in_dim: int, out_dim: int, hidden_sizes: list[int], activation: str = "relu") -> nn.Module:
    """An MLP, or a single affine layer when ``hidden_sizes`` is empty (the linear policy class)."""
    if not hidden_sizes:
        return nn.Linear(in_dim, out_dim)
    activations = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}
    return MLP(in_features=in_dim, out_features=out_dim, num_cells=list(hidden_sizes),
               activation_class=activations[activation])


def make_actor(obs_dim: int, action_dim: int, cfg: dict) -> TensorDictModule:
    """Deterministic actor ``observation -> action`` (regresses the commanded action)."""
    net = make_network(obs_dim, action_dim, cfg.get("hidden_sizes", []), cfg.get("activation", "relu"))
    return TensorDictModule(net, in_keys=["observation"], out_keys=["action"])


def make_discriminator(obs_dim: int, action_dim: int, cfg: dict) -> TensorDictModule:
    """Adversary ``f(s_{t-k})`` of the minimax game: instrument -> action-sized vector."""
    net = make_network(obs_dim, action_dim, cfg.get("hidden_sizes", []), cfg.get("activation", "relu"))
    return TensorDictModule(net, in_keys=["iv_observation"], out_keys=["iv_critic"])


# ----------------------------------------------------------------------------- data
def valid_steps(data: TensorDictBase, *mask_keys) -> TensorDictBase:
    """Flattens ``[N, T]`` data to the ``[M]`` rows where every given mask is True."""
    keep = torch.ones(data.shape, dtype=torch.bool)
    for key in mask_keys:
        if key in data.keys(True):
            keep &= data.get(key).reshape(data.shape).bool()
    flat = data[keep]
    if flat.numel() == 0:
        raise ValueError(f"No valid steps left after masking with {mask_keys}.")
    return flat


def make_buffer(data: TensorDictBase, batch_size: int, seed: int) -> TensorDictReplayBuffer:
    """A replay buffer holding ``data`` (flat) and sampling seeded batches of ``batch_size``."""
    generator = torch.Generator().manual_seed(seed)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(data.numel()),
        sampler=RandomSampler(),
        batch_size=min(batch_size, data.numel()),
        generator=generator,
    )
    buffer.extend(data.reshape(-1))
    return buffer


# ----------------------------------------------------------------------------- training
@dataclass
class TrainLog:
    """Loss curves of one training run (``loss_*`` keys → values every ``log_every`` steps)."""

    history: dict[str, list[float]] = field(default_factory=dict)
    seconds: float = 0.0

    def last(self, key: str) -> float:
        return self.history[key][-1]


def train_loss(
    loss_module: nn.Module,
    buffer: TensorDictReplayBuffer,
    optimizer: torch.optim.Optimizer,
    *,
    steps: int,
    log_every: int = 100,
    logger=None,
    log_prefix: str = "",
    progress: bool = True,
    desc: str = "train",
    lr_schedule: str = "constant",
) -> TrainLog:
    """Minimises the sum of the ``loss_*`` outputs of ``loss_module`` for ``steps`` batches.

    With several players (``loss_actor`` + ``loss_discriminator`` of :class:`~c2l_rl.MinimaxIVLoss`)
    each loss depends only on its own player's parameters, so one backward of the sum and one
    (optimistic) optimiser step with a parameter group per player is a simultaneous game step.
    ``lr_schedule="linear"`` decays the learning rate linearly to 0, which lets optimistic
    steps settle on the equilibrium instead of orbiting it at a distance of order ``lr``.
    """
    if lr_schedule not in ("constant", "linear"):
        raise ValueError(f"lr_schedule must be 'constant' or 'linear', got {lr_schedule!r}.")
    scheduler = None
    if lr_schedule == "linear":
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda i: 1.0 - i / steps)
    log = TrainLog()
    start = time.perf_counter()
    bar = tqdm(range(steps), desc=desc, disable=not progress, leave=False, mininterval=1.0)
    for step in bar:
        batch = buffer.sample()
        out = loss_module(batch)
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        if step % log_every == 0 or step == steps - 1:
            values = {k: float(v.detach()) for k, v in out.items() if v.numel() == 1}
            for key, value in values.items():
                log.history.setdefault(key, []).append(value)
                if logger is not None:
                    logger.log_scalar(f"{log_prefix}{key}", value, step=step)
            bar.set_postfix({k: f"{v:.3g}" for k, v in values.items() if k.startswith("loss_")})
    log.seconds = time.perf_counter() - start
    return log


def frozen_copy(module: nn.Module) -> nn.Module:
    """A detached copy (no grad) of a trained module, e.g. the BC policy used for resampling."""
    clone = copy.deepcopy(module)
    for p in clone.parameters():
        p.requires_grad_(False)
    return clone


# ----------------------------------------------------------------------------- Stage II methods
def make_rollout_env(env_name: str, batch: int, env_kwargs: dict | None = None):
    """A batched, restorable env for ``resample_from_iv``: vectorised for ``Linear``, SerialEnv otherwise."""
    from functools import partial

    from torchrl.envs import SerialEnv

    from c2l_rl import make_env

    env_kwargs = dict(env_kwargs or {})
    if env_name == "Linear":
        return make_env("Linear", batch_size=[batch], **env_kwargs)
    return SerialEnv(batch, partial(make_env, env_name, **env_kwargs))


def method_lag(method: str, lag: int | None) -> int:
    """The instrument lag a method uses: 1 for the Swamy et al. baselines, Stage I's for C2L / C2L*."""
    if method in ("doubil", "residuil"):
        return 1
    if lag is None:
        raise ValueError(f"{method} needs the lag found by Stage I, but Stage I rejected every candidate lag.")
    return lag


def train_policy(
    method: str,
    data: TensorDictBase,
    *,
    lag: int | None,
    env_name: str,
    cfg: dict,
    seed: int,
    env_kwargs: dict | None = None,
    bc_policy: TensorDictModule | None = None,
    logger=None,
    progress: bool = True,
) -> tuple[TensorDictModule, TrainLog]:
    """Trains one of :data:`METHODS` on ``[N, T]`` demonstrations and returns ``(actor, log)``.

    ``c2l`` / ``doubil`` roll ``bc_policy`` (trained here with BC when not given) out of the
    simulator from ``s_{t-k}``; ``c2l_star`` / ``residuil`` play the minimax IV game.
    """
    from torchrl.objectives import BCLoss

    from c2l_rl import IVFinder, MinimaxIVLoss, OptimisticAdam, ResamplingIVLoss, resample_from_iv

    if method not in METHODS:
        raise ValueError(f"Unknown method {method!r}; choose one of {', '.join(METHODS)}.")
    torch.manual_seed(seed)
    obs_dim = data["observation"].shape[-1]
    action_dim = data["action"].shape[-1]
    actor = make_actor(obs_dim, action_dim, cfg["actor"])
    train_cfg = cfg["train"]
    mask = ("collector", "mask")
    prefix = f"{method}/"

    if method == "bc":
        with warnings.catch_warnings():
            # torchrl 0.14's BCLoss does not annotate the target params it creates; harmless.
            warnings.filterwarnings("ignore", message="The name target_actor_network_params")
            loss = BCLoss(actor, loss_function="l2")
        buffer = make_buffer(valid_steps(data, mask), train_cfg["batch_size"], seed)
        optimizer = torch.optim.Adam(actor.parameters(), lr=train_cfg["lr"], weight_decay=train_cfg["weight_decay"])
        log = train_loss(loss, buffer, optimizer, steps=train_cfg["steps"], log_every=train_cfg["log_every"],
                         logger=logger, log_prefix=prefix, progress=progress, desc=method)
        return actor, log

    k = method_lag(method, lag)
    annotated = IVFinder(lag=k)(data.clone())
    if method in ("residuil", "c2l_star"):
        mm = cfg["minimax"]
        discriminator = make_discriminator(obs_dim, action_dim, cfg["discriminator"])
        loss = MinimaxIVLoss(actor, discriminator, bc_coeff=mm["bc_coeff"],
                             discriminator_penalty=mm["discriminator_penalty"])
        optimizer = OptimisticAdam(
            [{"params": list(loss.actor_network_params.values(True, True))},
             {"params": list(loss.discriminator_network_params.values(True, True))}],
            lr=mm["lr"], betas=tuple(mm["betas"]), weight_decay=train_cfg["weight_decay"],
        )
    else:
        rs = cfg["resampling"]
        if bc_policy is None:
            bc_policy, _ = train_policy("bc", data, lag=None, env_name=env_name, cfg=cfg, seed=seed,
                                        env_kwargs=env_kwargs, logger=logger, progress=progress)
        annotated = resample_from_iv(
            lambda batch: make_rollout_env(env_name, batch, env_kwargs), frozen_copy(bc_policy), annotated, k,
            num_samples=rs["num_samples"], seed=seed, batch_size=rs["batch_size"],
        )
        loss = ResamplingIVLoss(actor, double_sample=rs["double_sample"])
        optimizer = torch.optim.Adam(actor.parameters(), lr=train_cfg["lr"], weight_decay=train_cfg["weight_decay"])
    schedule = cfg["minimax"].get("lr_schedule", "constant") if method in ("residuil", "c2l_star") else "constant"
    buffer = make_buffer(valid_steps(annotated, mask, "iv_mask"), train_cfg["batch_size"], seed)
    log = train_loss(loss, buffer, optimizer, steps=train_cfg["steps"], log_every=train_cfg["log_every"],
                     logger=logger, log_prefix=prefix, progress=progress, desc=method, lr_schedule=schedule)
    return actor, log


def linear_gain_error(actor: TensorDictModule, expert_gain: torch.Tensor) -> float | None:
    """Relative error ``|K_hat - K| / |K|`` of a linear actor ``a = W s + b`` (``K_hat = -W``), else None."""
    net = actor.module
    if not isinstance(net, nn.Linear):
        return None
    gain = -net.weight.detach()
    return float(torch.linalg.norm(gain - expert_gain) / torch.linalg.norm(expert_gain))


def stage1_options(cfg: dict, env_name: str) -> dict:
    """``regression``, ``aggregate`` and ``group_steps`` of :func:`c2l_rl.find_valid_iv`.

    ``auto`` (or a missing key) reads ``cfg["stage1_defaults"][env]``; ``group_steps`` follows the
    chosen aggregate's default only when ``aggregate`` itself is ``auto``.
    """
    defaults = (cfg.get("stage1_defaults") or {}).get(env_name, {"regression": "nonlinear", "aggregate": "pooled"})
    options = {}
    for key in ("regression", "aggregate"):
        value = cfg.get(key, "auto")
        options[key] = defaults[key] if value in (None, "auto") else value
    if cfg.get("aggregate", "auto") in (None, "auto"):
        options["group_steps"] = defaults.get("group_steps")
    else:
        options["group_steps"] = cfg.get("group_steps")
    return options


def run_stage1(data: TensorDictBase, cfg: dict, env_name: str, seed: int):
    """Stage I on ``data`` with the config's options; returns the search result (``.lag``)."""
    from c2l_rl import find_valid_iv

    options = stage1_options(cfg, env_name)
    return find_valid_iv(data, max_lag=cfg["max_lag"], alpha=cfg["alpha"], seed=seed, **options), options
