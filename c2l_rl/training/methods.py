"""``train_policy``: one call per imitation method on ``[N, T]`` demonstrations, dispatched through :data:`METHODS`.

Methods: ``bc`` (torchrl's ``BCLoss``), ``doubil`` / ``c2l`` (:class:`~c2l_rl.ResamplingIVLoss` on
:func:`~c2l_rl.resample_from_iv` rollouts, lag 1 / Stage I's lag), ``residuil`` / ``c2l_star`` (the
:class:`~c2l_rl.MinimaxIVLoss` game with :class:`~c2l_rl.OptimisticAdam`, lag 1 / Stage I's lag) and DML-IL.
:func:`register_method` adds one (a name, a trainer taking a :class:`TrainContext`, and which lag it uses).
The config ``cfg`` is a :class:`~c2l_rl.training.config.Stage2Config` or a partial mapping of its sections
(a dict or an OmegaConf ``DictConfig``): a key it does not give takes the default, an unknown key is an error.

Design: docs/stage2.md#one-call-per-method.

Examples:
    >>> from c2l_rl import collect_demonstrations, load_expert, make_env
    >>> from c2l_rl.training.methods import METHODS, train_policy
    >>> sorted(METHODS)
    ['bc', 'c2l', 'c2l_star', 'dml_il', 'dml_il_true', 'doubil', 'residuil']
    >>> data = collect_demonstrations(make_env("Linear", batch_size=[8], max_steps=30), load_expert("Linear"), 8,
    ...                               max_steps=30, seed=0, confounding={"duration": 3, "scale": 0.3})
    >>> cfg = {"train": {"steps": 50}, "minimax": {"warm_start_steps": 20}}
    >>> actor, log = train_policy("c2l_star", data, lag=2, env_name="Linear", cfg=cfg, seed=0, progress=False)
    >>> log.steps, actor.out_keys
    (50, ['action'])
"""
from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from typing import Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import EnvBase
from torchrl.objectives import BCLoss

from c2l_rl.data.resampling import NO_SIM_STATE_MESSAGE, RESAMPLED_KEY, resample_from_iv
from c2l_rl.envs.rollout import RolloutEnvFactory
from c2l_rl.instruments import IV_LAG_KEY, IV_MASK_KEY, annotate_instrument
from c2l_rl.objectives.minimax import MinimaxIVLoss
from c2l_rl.objectives.resampling import ESTIMATORS, ResamplingIVLoss
from c2l_rl.optim.optimistic import OptimisticAdam
from c2l_rl.training.config import Stage2Config
from c2l_rl.training.dml import train_dml_il
from c2l_rl.training.convergence import ConvergenceMonitor, MomentViolation, split_trajectories
from c2l_rl.training.loop import TrainLog, frozen_copy, make_buffer, train_loss, valid_steps
from c2l_rl.training.networks import make_actor, make_discriminator
from c2l_rl.transforms.iv import IVFinder
from c2l_rl.validation import check_device, check_seed

__all__ = [
    "METHODS",
    "MethodSpec",
    "game_weight_decays",
    "resampling_estimator",
    "LAG_SOURCES",
    "TrainContext",
    "lag_source",
    "linear_gain_error",
    "make_rollout_env",
    "method_lag",
    "presampled",
    "register_method",
    "train_policy",
]

_MASK = ("collector", "mask")

@dataclass(frozen=True)
class TrainContext:
    """What a trainer gets: the :func:`train_policy` arguments, ``cfg`` resolved and ``lag`` the one in use."""

    method: str
    data: TensorDictBase
    lag: int | None
    env_name: str
    cfg: dict
    seed: int
    env_kwargs: dict | None
    bc_policy: TensorDictModule | None
    logger: object
    progress: bool
    device: torch.device = torch.device("cpu")
    compile: bool = False

    @property
    def obs_dim(self) -> int:
        return int(self.data["observation"].shape[-1])

    @property
    def action_dim(self) -> int:
        return int(self.data["action"].shape[-1])


Trainer = Callable[[TrainContext], "tuple[TensorDictModule, TrainLog]"]


@dataclass(frozen=True)
class MethodSpec:
    """A registered method.

    Attributes:
        name: the method's name in configs.
        trainer: ``trainer(ctx) -> (actor, log)``.
        lag: ``"none"`` (no instrument), ``"one"`` (Swamy et al.'s lag 1), ``"stage1"`` (the lag Stage I
            found) or ``"true"`` (the true lag ``d - 1`` of the confounder, given by the caller: an oracle).
    """

    name: str
    trainer: Trainer
    lag: str


#: Where a method's instrument lag comes from (see :class:`MethodSpec`).
LAG_SOURCES = ("none", "one", "stage1", "true")

#: Registered methods, by name (``register_method`` adds one).
METHODS: dict[str, MethodSpec] = {}


def register_method(name: str, trainer: Trainer, *, lag: str = "stage1", replace: bool = False) -> MethodSpec:
    """Registers a method for :func:`train_policy` (see :class:`MethodSpec`)."""
    if lag not in LAG_SOURCES:
        raise ValueError(f"lag must be one of {', '.join(map(repr, LAG_SOURCES))}, got {lag!r}.")
    if name in METHODS and not replace:
        raise ValueError(f"A method named {name!r} is already registered; pass replace=True to override it.")
    METHODS[name] = MethodSpec(name, trainer, lag)
    return METHODS[name]


def method_lag(method: str, lag: int | None) -> int | None:
    """The instrument lag a method uses: 1 for the Swamy et al. baselines, ``lag`` (Stage I's, or the true
    one for an oracle method) for C2L / C2L* / DML-IL, None for BC."""
    spec = _spec(method)
    if spec.lag == "none":
        return None
    if spec.lag == "one":
        return 1
    if lag is None:
        if spec.lag == "true":
            raise ValueError(f"{method} is an oracle: it needs the true lag d - 1 of the confounder, but got lag=None.")
        raise ValueError(f"{method} needs the lag found by Stage I, but got lag=None: Stage I rejected every "
                         "candidate lag (or no lag was given).")
    return lag


def lag_source(method: str) -> str:
    """Where ``method``'s lag comes from: one of :data:`LAG_SOURCES`.

    Examples:
        >>> lag_source("bc"), lag_source("residuil"), lag_source("c2l_star"), lag_source("dml_il_true")
        ('none', 'one', 'stage1', 'true')
    """
    return _spec(method).lag


def _spec(method: str) -> MethodSpec:
    if method not in METHODS:
        raise ValueError(f"Unknown method {method!r}; choose one of {', '.join(METHODS)}.")
    return METHODS[method]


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
    device=None,
    compile: bool = False,
) -> tuple[TensorDictModule, TrainLog]:
    """Trains one of :data:`METHODS` on ``[N, T]`` demonstrations and returns ``(actor, log)``.

    Args:
        method: a key of :data:`METHODS`.
        data: ``[N, T]`` demonstrations (``observation``, ``action``, ``sim_state`` for the
            resampling methods, ``("collector", "mask")``).

    Keyword Args:
        lag: the lag Stage I found (``None`` if it rejected every lag; only the ``stage1`` methods need it).
        env_name: the env the data come from (the resampling methods restore its simulator).
        cfg: the options: a :class:`~c2l_rl.training.config.Stage2Config` or a partial mapping of it.
        seed: seeds the networks' initialisation, the batches, held-out splits and resampling.
        env_kwargs: kwargs of :func:`c2l_rl.make_env` for the rollout env.
        bc_policy: a trained BC policy: the rollout policy of ``c2l`` / ``doubil`` and the warm
            start of ``c2l_star`` / ``residuil`` (trained here when not given and needed).
        logger: a torchrl logger (``log_scalar``), or ``None``.
        progress: show a progress bar.
        device: where the networks and the training batches live (``None``: the CPU; ``"cuda"``, ...). The
            simulator rollouts of C2L / DoubIL run on the CPU, and the returned actor is on the CPU (where the
            envs evaluate it). DML-IL trains on the CPU only.
        compile: run the training losses through ``torch.compile`` (the first steps pay the compilation; DML-IL's
            is not compiled).
    """
    spec = _spec(method)
    if not isinstance(data, TensorDictBase) or data.batch_dims != 2:
        raise ValueError(f"data must be [N, T] demonstrations, got batch size {getattr(data, 'batch_size', None)}.")
    seed = check_seed(seed, allow_none=False)
    ctx = TrainContext(method, data, method_lag(method, lag), env_name, Stage2Config.from_mapping(cfg).as_dict(), seed,
                       dict(env_kwargs or {}), bc_policy, logger, progress, check_device(device), bool(compile))
    torch.manual_seed(seed)
    actor, log = spec.trainer(ctx)
    return actor.to("cpu"), log


# --------------------------------------------------------------------------- trainers
def _buffer(loss: nn.Module, steps: TensorDictBase, batch_size: int, seed: int, device: torch.device):
    """A replay buffer of the valid ``steps`` on ``device``, holding only the entries ``loss`` reads."""
    keys = [k for k in loss.in_keys if k in steps.keys(True)]
    return make_buffer(steps.select(*keys), batch_size, seed, device=device)


def _train_bc(ctx: TrainContext, *, steps: int | None = None) -> tuple[TensorDictModule, TrainLog]:
    train_cfg = ctx.cfg["train"]
    actor = make_actor(ctx.obs_dim, ctx.action_dim, ctx.cfg["actor"]).to(ctx.device)
    with warnings.catch_warnings():
        # torchrl 0.14's BCLoss does not annotate the target params it creates; harmless.
        warnings.filterwarnings("ignore", message="The name target_actor_network_params")
        loss = BCLoss(actor, loss_function="l2")
    buffer = _buffer(loss, valid_steps(ctx.data, _MASK), train_cfg["batch_size"], ctx.seed, ctx.device)
    optimizer = torch.optim.Adam(actor.parameters(), lr=train_cfg["lr"], weight_decay=train_cfg["weight_decay"])
    log = train_loss(loss, buffer, optimizer, steps=steps or train_cfg["steps"], log_every=train_cfg["log_every"],
                     logger=ctx.logger, log_prefix="bc/", progress=ctx.progress, desc="bc", compile=ctx.compile)
    return actor, log


def _bc_for(ctx: TrainContext, *, steps: int | None = None) -> TensorDictModule:
    """The given BC policy, or one trained on the data with the same seed (as a ``bc`` run would be)."""
    if ctx.bc_policy is not None:
        return ctx.bc_policy
    with torch.random.fork_rng():
        torch.manual_seed(ctx.seed)
        bc, _ = _train_bc(ctx, steps=steps)
    return bc


def _warm_start(actor: TensorDictModule, ctx: TrainContext) -> None:
    """Loads BC weights into ``actor`` (the given BC policy's if it has the same architecture)."""
    mm = ctx.cfg["minimax"]
    source = ctx.bc_policy
    target = actor.state_dict()
    if source is not None:
        weights = source.state_dict()
        if weights.keys() != target.keys() or any(weights[k].shape != target[k].shape for k in target):
            source = None  # another architecture: train a matching one
    if source is None:
        source = _bc_for(dataclasses.replace(ctx, bc_policy=None), steps=mm["warm_start_steps"])
    actor.load_state_dict(source.state_dict())


def _train_minimax(ctx: TrainContext) -> tuple[TensorDictModule, TrainLog]:
    mm, train_cfg = ctx.cfg["minimax"], ctx.cfg["train"]
    instrument = mm["adversary_instrument"]
    actor = make_actor(ctx.obs_dim, ctx.action_dim, ctx.cfg["actor"])
    discriminator = make_discriminator(ctx.obs_dim, ctx.action_dim, ctx.cfg["discriminator"], instrument=instrument)
    actor, discriminator = actor.to(ctx.device), discriminator.to(ctx.device)
    data, monitor = ctx.data, None
    if mm["holdout_fraction"]:
        data, heldout = split_trajectories(ctx.data, mm["holdout_fraction"], seed=ctx.seed)
        criterion = MomentViolation(heldout, lag=ctx.lag, instrument=instrument, seed=ctx.seed)
        monitor = ConvergenceMonitor(lambda: criterion(actor), actor, every=mm["eval_every"],
                                     patience=mm["patience"], keep_best=mm["select"] == "best")
    if mm["warm_start"]:  # a BC policy trained here sees the training trajectories only
        _warm_start(actor, dataclasses.replace(ctx, data=data))
    annotated = annotate_instrument(data.clone(), ctx.lag, instrument=instrument)
    loss = MinimaxIVLoss(actor, discriminator, bc_coeff=mm["bc_coeff"],
                         discriminator_penalty=mm["discriminator_penalty"])
    actor_decay, adversary_decay = game_weight_decays(ctx.cfg)
    optimizer = OptimisticAdam(
        [{"params": list(loss.actor_network_params.values(True, True)), "weight_decay": actor_decay},
         {"params": list(loss.discriminator_network_params.values(True, True)), "weight_decay": adversary_decay}],
        lr=mm["lr"], betas=tuple(mm["betas"]),
    )
    buffer = _buffer(loss, valid_steps(annotated, _MASK, IV_MASK_KEY), mm["batch_size"] or train_cfg["batch_size"],
                     ctx.seed, ctx.device)
    log = train_loss(loss, buffer, optimizer, steps=mm["steps"] or train_cfg["steps"],
                     log_every=train_cfg["log_every"], logger=ctx.logger, log_prefix=f"{ctx.method}/",
                     progress=ctx.progress, desc=ctx.method, lr_schedule=mm["lr_schedule"], monitor=monitor,
                     compile=ctx.compile)
    return actor, log


def game_weight_decays(cfg: dict) -> tuple[float, float]:
    """The weight decays ``(actor, adversary)`` of the game's two players in a resolved ``cfg``.

    ``minimax.weight_decay`` (``None``: ``train.weight_decay``) is the actor's, and the adversary's unless
    ``minimax.adversary_weight_decay`` sets its own.

    Examples:
        >>> game_weight_decays(Stage2Config.from_mapping({"train": {"weight_decay": 1e-4}}).as_dict())
        (0.0001, 0.0001)
        >>> options = {"minimax": {"weight_decay": 5e-3, "adversary_weight_decay": 0.0}}
        >>> game_weight_decays(Stage2Config.from_mapping(options).as_dict())
        (0.005, 0.0)
    """
    mm = cfg["minimax"]
    actor = float(cfg["train"]["weight_decay"] if mm["weight_decay"] is None else mm["weight_decay"])
    adversary = actor if mm.get("adversary_weight_decay") is None else float(mm["adversary_weight_decay"])
    for name, value in (("minimax.weight_decay", actor), ("minimax.adversary_weight_decay", adversary)):
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}.")
    return actor, adversary


def resampling_estimator(estimator: str, hidden_sizes) -> str:
    """The :class:`~c2l_rl.ResamplingIVLoss` estimator of C2L / DoubIL; ``"auto"`` decides by the policy class.

    ``"auto"``: ``"double_sample"`` (unbiased) for a linear policy, whose loss on a fixed set of draws has
    a minimum (the spread of the states between steps outweighs the spread of a step's draws), and
    ``"sample_mean"`` (bounded below, bias ``Var / S``) for a network, which can tell a step's draws apart
    and run the double-sample loss off to minus infinity.

    Examples:
        >>> resampling_estimator("auto", []), resampling_estimator("auto", [256, 256])
        ('double_sample', 'sample_mean')
        >>> resampling_estimator("mse", [64])
        'mse'
    """
    if estimator == "auto":
        return "sample_mean" if list(hidden_sizes or []) else "double_sample"
    if estimator not in ESTIMATORS:
        raise ValueError(f"resampling.estimator must be 'auto' or one of {ESTIMATORS}, got {estimator!r}.")
    return estimator


def presampled(data: TensorDictBase, lag: int) -> bool:
    """Whether ``data`` already holds :func:`~c2l_rl.resample_from_iv`'s draws for ``lag`` (C2L and DoubIL then
    train on them as they are, without a BC policy or rollouts: resample once, train several policies).

    Raises:
        ValueError: for draws without their ``iv_lag`` annotation, or made for another lag.

    Examples:
        >>> from c2l_rl import IVFinder, make_env, resample_from_iv
        >>> expert = make_env("Linear").base_env.expert_policy()
        >>> demos = IVFinder(lag=2)(make_env("Linear", seed=1).rollout(20, expert).unsqueeze(0))
        >>> presampled(demos, 2)
        False
        >>> presampled(resample_from_iv(make_env("Linear", batch_size=[8]), expert, demos, seed=0), 2)
        True
    """
    if RESAMPLED_KEY not in data.keys():
        return False
    if IV_LAG_KEY not in data.keys():
        raise ValueError(f"The demonstrations hold {RESAMPLED_KEY!r} but no {IV_LAG_KEY!r}: resample them with "
                         "c2l_rl.resample_from_iv on IVFinder-annotated data.")
    lags = torch.unique(data.get(IV_LAG_KEY))
    if lags.numel() != 1 or int(lags) != lag:
        raise ValueError(f"The demonstrations hold resampled states for lag {lags.tolist()}, but the method's lag "
                         f"is {lag}: resample them at lag {lag}, or drop {RESAMPLED_KEY!r}.")
    return True


def _train_resampling(ctx: TrainContext) -> tuple[TensorDictModule, TrainLog]:
    rs, train_cfg = ctx.cfg["resampling"], ctx.cfg["train"]
    if presampled(ctx.data, ctx.lag):
        annotated = ctx.data
    else:
        if "sim_state" not in ctx.data.keys():
            raise ValueError(NO_SIM_STATE_MESSAGE)  # before training BC for nothing
        bc = _bc_for(ctx)
        annotated = IVFinder(lag=ctx.lag)(ctx.data.clone())
        annotated = resample_from_iv(
            RolloutEnvFactory(ctx.env_name, ctx.env_kwargs), frozen_copy(bc).to("cpu"), annotated,
            num_samples=rs["num_samples"], seed=ctx.seed, batch_size=rs["batch_size"],
            memory_budget_mb=rs["memory_budget_mb"], action_model=rs["action_model"], conditional=rs["conditional"],
            progress=ctx.progress,
        )
    actor = make_actor(ctx.obs_dim, ctx.action_dim, ctx.cfg["actor"]).to(ctx.device)
    loss = ResamplingIVLoss(actor, estimator=resampling_estimator(rs["estimator"], ctx.cfg["actor"]["hidden_sizes"]))
    optimizer = torch.optim.Adam(actor.parameters(), lr=train_cfg["lr"], weight_decay=train_cfg["weight_decay"])
    buffer = _buffer(loss, valid_steps(annotated, _MASK, IV_MASK_KEY), train_cfg["batch_size"], ctx.seed, ctx.device)
    log = train_loss(loss, buffer, optimizer, steps=train_cfg["steps"], log_every=train_cfg["log_every"],
                     logger=ctx.logger, log_prefix=f"{ctx.method}/", progress=ctx.progress, desc=ctx.method,
                     compile=ctx.compile)
    return actor, log


register_method("bc", _train_bc, lag="none")
register_method("doubil", _train_resampling, lag="one")
register_method("residuil", _train_minimax, lag="one")
register_method("c2l", _train_resampling, lag="stage1")
register_method("c2l_star", _train_minimax, lag="stage1")


def _train_dml_il(ctx: TrainContext) -> tuple[TensorDictModule, TrainLog]:
    if ctx.device.type != "cpu":
        raise ValueError(f"DML-IL trains on the CPU only (its folded nuisance networks have no device option); got "
                         f"device={str(ctx.device)!r}. Pass device='cpu' (or None) for dml_il / dml_il_true.")
    return train_dml_il(ctx.data, lag=ctx.lag, cfg=ctx.cfg, seed=ctx.seed, logger=ctx.logger, progress=ctx.progress)


# dml_il takes Stage I's lag; dml_il_true is the same estimator given the true lag d - 1 (an oracle row)
register_method("dml_il", _train_dml_il, lag="stage1")
register_method("dml_il_true", _train_dml_il, lag="true")


# --------------------------------------------------------------------------- helpers
def make_rollout_env(env_name: str, batch: int, env_kwargs: dict | None = None) -> EnvBase:
    """A batched, restorable env for ``resample_from_iv`` (see :class:`~c2l_rl.envs.rollout.RolloutEnvFactory`)."""
    return RolloutEnvFactory(env_name, env_kwargs)(batch)


def linear_gain_error(actor: TensorDictModule, expert_gain: torch.Tensor) -> float | None:
    """Relative error ``|K_hat - K| / |K|`` of a linear actor ``a = W s + b`` (``K_hat = -W``), else None."""
    net = actor.module
    if not isinstance(net, nn.Linear):
        return None
    gain = -net.weight.detach()
    return float(torch.linalg.norm(gain - expert_gain) / torch.linalg.norm(expert_gain))
