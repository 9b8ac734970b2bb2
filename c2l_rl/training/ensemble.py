"""Seed ensembles: one method trained for several seeds as a single vectorised model.

:func:`train_policies` returns one ``(actor, log)`` per seed, as :func:`~c2l_rl.training.methods.train_policy` does
for one, but stacks the seeds' weights along a leading dimension (:class:`StackedNetwork`) and trains them with one
backward per step. Each seed keeps its initial weights, batch order, warm start and resampling stream, so its
actor is the one ``train_policy`` returns for that seed, up to float rounding. Options that need per-seed control
flow, small data and DML-IL run seed after seed instead; :attr:`EnsembleRun.vectorised` says which path ran.

Design (why the seeds stay exact, what runs seed by seed): docs/stage2.md#seed-ensembles.

Examples:
    >>> from c2l_rl import collect_demonstrations, load_expert, make_env
    >>> from c2l_rl.training.ensemble import train_policies
    >>> data = collect_demonstrations(make_env("Linear", batch_size=[8], max_steps=30), load_expert("Linear"), 8,
    ...                               max_steps=30, seed=0, confounding={"duration": 3, "scale": 0.3})
    >>> runs = train_policies("bc", data, seeds=[0, 1, 2], lag=None, env_name="Linear",
    ...                       cfg={"train": {"steps": 50}}, progress=False)
    >>> len(runs), runs[0][1].steps, runs[0][0].out_keys
    (3, 50, ['action'])
"""
from __future__ import annotations

import time
import warnings
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.objectives import BCLoss
from tqdm import tqdm

from c2l_rl.data.resampling import NO_SIM_STATE_MESSAGE, resample_from_iv
from c2l_rl.envs.rollout import RolloutEnvFactory
from c2l_rl.instruments import IV_MASK_KEY, annotate_instrument
from c2l_rl.policies.folded import FoldedMLP
from c2l_rl.objectives.minimax import MinimaxIVLoss
from c2l_rl.objectives.resampling import ResamplingIVLoss
from c2l_rl.optim.optimistic import OptimisticAdam
from c2l_rl.training.loop import TrainLog, frozen_copy, valid_steps
from c2l_rl.training.config import Stage2Config
from c2l_rl.training.methods import game_weight_decays, method_lag, presampled, resampling_estimator, train_policy
from c2l_rl.training.networks import ConcatInputs, make_actor, make_discriminator
from c2l_rl.transforms.iv import IVFinder
from c2l_rl.validation import check_device, check_int, check_seed

__all__ = ["EnsembleRun", "StackedNetwork", "train_policies"]

_MASK = ("collector", "mask")
#: Methods whose seeds train as one vectorised model (the others run seed after seed).
VECTORISED_METHODS = ("bc", "doubil", "c2l", "residuil", "c2l_star")


class StackedNetwork(nn.Module):
    """``K`` networks of one architecture (``make_network``'s MLP or affine layer) evaluated together.

    The input's leading dimension holds the ``K`` members' rows one member after the other (``[K * B, ...,
    in]``, as a ``[K, B]`` batch flattened by a loss module); the output has the same leading shape.

    Args:
        networks: ``K >= 1`` networks with the same layer sizes (``nn.Linear`` layers separated by one
            activation), e.g. ``[make_network(...) for seed in seeds]``.
        activation: their activation (``"relu"``, ``"tanh"`` or ``"elu"``).

    Keyword Args:
        record_output: keep the last output in :attr:`last_output` (in the autograd graph), for penalties
            computed per member.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> nets = [nn.Linear(3, 2) for _ in range(4)]
        >>> stacked = StackedNetwork(nets, "relu")
        >>> x = torch.randn(4 * 5, 3)
        >>> torch.allclose(stacked(x)[5:10], nets[1](x[5:10]), atol=1e-6)
        True
    """

    def __init__(self, networks: Sequence[nn.Module], activation: str = "relu", *, record_output: bool = False):
        super().__init__()
        networks = list(networks)
        if not networks:
            raise ValueError("StackedNetwork needs at least one network.")
        layers = [_linear_layers(net) for net in networks]
        shapes = [tuple(layer.weight.shape for layer in net) for net in layers]
        if any(s != shapes[0] for s in shapes):
            raise ValueError(f"Every network must have the same layer sizes, got {sorted(set(shapes))}.")
        sizes = [layers[0][0].in_features, *[layer.out_features for layer in layers[0]]]
        self.members = len(networks)
        self.folded = FoldedMLP(self.members, sizes[0], sizes[-1], sizes[1:-1], activation)
        with torch.no_grad():
            for i in range(len(sizes) - 1):
                self.folded.weights[i].copy_(torch.stack([net[i].weight.T for net in layers]))
                self.folded.biases[i].copy_(torch.stack([net[i].bias[None] for net in layers]))
        self.record_output = record_output
        self.last_output: torch.Tensor | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[0] % self.members:
            raise ValueError(f"The leading dimension {x.shape[0]} is not a multiple of the {self.members} members.")
        out = self.folded(x.reshape(self.members, -1, x.shape[-1]))
        out = out.reshape(*x.shape[:-1], out.shape[-1])
        if self.record_output:
            self.last_output = out
        return out

    def member(self, index: int, network: nn.Module) -> nn.Module:
        """``network`` (same architecture) with member ``index``'s weights loaded; returns it."""
        index = check_int("index", index, minimum=0)
        if index >= self.members:
            raise ValueError(f"index must be < {self.members}, got {index}.")
        with torch.no_grad():
            for i, layer in enumerate(_linear_layers(network)):
                layer.weight.copy_(self.folded.weights[i][index].T)
                layer.bias.copy_(self.folded.biases[i][index, 0])
        return network


def _linear_layers(network: nn.Module) -> list[nn.Linear]:
    layers = [m for m in network.modules() if isinstance(m, nn.Linear)]
    if not layers:
        raise ValueError(f"{type(network).__name__} has no nn.Linear layer to stack.")
    return layers


class EnsembleRun(list):
    """The ``(actor, log)`` of each seed, in the order of ``seeds``; ``vectorised`` tells which path trained them."""

    vectorised: bool = False


def train_policies(
    method: str,
    data: TensorDictBase | Sequence[TensorDictBase],
    *,
    seeds: Sequence[int],
    lag: int | Sequence[int | None] | None,
    env_name: str,
    cfg: dict,
    env_kwargs: dict | None = None,
    bc_policies: Sequence[TensorDictModule] | None = None,
    logger=None,
    progress: bool = True,
    device=None,
    compile: bool = False,
) -> EnsembleRun:
    """Trains ``method`` once per seed, the seeds as one vectorised model; returns one ``(actor, log)`` per seed.

    Args:
        method: a key of :data:`~c2l_rl.training.methods.METHODS`.
        data: ``[N, T]`` demonstrations shared by every seed, or one dataset per seed (as in a sweep, whose
            seed is also the dataset's).

    Keyword Args:
        seeds: the training seeds (distinct).
        lag: Stage I's lag (or the true one for an oracle method), one for all seeds or one per seed.
        env_name, cfg, env_kwargs, logger, progress, device, compile: as
            :func:`~c2l_rl.training.methods.train_policy`
            (the stacked model and its rows live on ``device``; the returned actors are on the CPU).
        bc_policies: one trained BC policy per seed (the rollout policy of C2L / DoubIL and the warm start of
            the game); trained here, as one ensemble, when not given and needed.

    Returns:
        an :class:`EnsembleRun` (a list of ``(actor, TrainLog)``); each log's ``seconds`` is the ensemble's
        wall time divided by the number of seeds.
    """
    seeds = [check_seed(s, allow_none=False) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be a non-empty list of distinct seeds, got {seeds!r}.")
    datasets = list(data) if isinstance(data, Sequence) else [data] * len(seeds)
    if len(datasets) != len(seeds):
        raise ValueError(f"Got {len(datasets)} datasets for {len(seeds)} seeds: give one dataset, or one per seed.")
    for d in datasets:
        if not isinstance(d, TensorDictBase) or d.batch_dims != 2:
            raise ValueError(f"data must be [N, T] demonstrations, got batch size {getattr(d, 'batch_size', None)}.")
    lags = list(lag) if isinstance(lag, Sequence) else [lag] * len(seeds)
    if len(lags) != len(seeds):
        raise ValueError(f"Got {len(lags)} lags for {len(seeds)} seeds: give one lag, or one per seed.")
    lags = [method_lag(method, k) for k in lags]  # validates the method and the lags
    if bc_policies is not None and len(bc_policies) != len(seeds):
        raise ValueError(f"Got {len(bc_policies)} BC policies for {len(seeds)} seeds.")
    resolved = Stage2Config.from_mapping(cfg).as_dict()
    device = check_device(device)
    run = _Ensemble(method, datasets, seeds, lags, env_name, resolved, dict(env_kwargs or {}),
                    list(bc_policies) if bc_policies is not None else None, logger, progress, device, bool(compile))
    if method in VECTORISED_METHODS and run.can_vectorise():
        return run.train()
    out = EnsembleRun(
        train_policy(method, d, lag=k, env_name=env_name, cfg=cfg, seed=s, env_kwargs=env_kwargs,
                     bc_policy=None if bc_policies is None else bc_policies[i], logger=logger, progress=progress,
                     device=device, compile=compile)
        for i, (d, k, s) in enumerate(zip(datasets, lags, seeds)))
    return out


class _Ensemble:
    """One vectorised training run of ``method`` over ``seeds`` (see :func:`train_policies`)."""

    def __init__(self, method, datasets, seeds, lags, env_name, cfg, env_kwargs, bc_policies, logger, progress,
                 device, compile):
        self.method, self.datasets, self.seeds, self.lags = method, datasets, seeds, lags
        self.env_name, self.cfg, self.env_kwargs = env_name, cfg, env_kwargs
        self.bc_policies, self.logger, self.progress, self.device = bc_policies, logger, progress, device
        self.compile = compile
        self.obs_dim = int(datasets[0]["observation"].shape[-1])
        self.action_dim = int(datasets[0]["action"].shape[-1])

    # ------------------------------------------------------------------ dispatch
    def can_vectorise(self) -> bool:
        if any(int(d["observation"].shape[-1]) != self.obs_dim or int(d["action"].shape[-1]) != self.action_dim
               for d in self.datasets):
            return False
        if self.method in ("residuil", "c2l_star") and self.cfg["minimax"]["holdout_fraction"]:
            return False  # the held-out monitor stops and restores each seed on its own schedule
        return all(int(valid_steps(d, _MASK).shape[0]) >= self._batch_size() for d in self.datasets)

    def _batch_size(self) -> int:
        if self.method in ("residuil", "c2l_star"):
            return int(self.cfg["minimax"]["batch_size"] or self.cfg["train"]["batch_size"])
        return int(self.cfg["train"]["batch_size"])

    def train(self) -> EnsembleRun:
        trainer = {"bc": self._train_bc, "doubil": self._train_resampling, "c2l": self._train_resampling,
                   "residuil": self._train_minimax, "c2l_star": self._train_minimax}[self.method]
        actors, logs = trainer()
        out = EnsembleRun(zip(actors, logs))
        out.vectorised = True
        return out

    # ------------------------------------------------------------------ networks
    def _networks(self, make, *, before=None) -> list[nn.Module]:
        """One network per seed, drawn under ``torch.manual_seed(seed)`` as ``train_policy`` draws it."""
        nets = []
        with torch.random.fork_rng():
            for i, seed in enumerate(self.seeds):
                torch.manual_seed(seed)
                if before is not None:
                    before(i)
                nets.append(make(i))
        return nets

    def _stack(self, modules: list[TensorDictModule], section: str, *, record: bool = False) -> TensorDictModule:
        """A TensorDictModule of the stacked networks with the members' keys (and input concatenation)."""
        first = modules[0]
        nets = [m.module.net if isinstance(m.module, ConcatInputs) else m.module for m in modules]
        stacked: nn.Module = StackedNetwork(nets, self.cfg[section].get("activation", "relu"), record_output=record)
        if isinstance(first.module, ConcatInputs):
            stacked = ConcatInputs(stacked)
        return TensorDictModule(stacked, in_keys=list(first.in_keys), out_keys=list(first.out_keys)).to(self.device)

    def _unstack(self, stacked: TensorDictModule, templates: list[TensorDictModule]) -> list[TensorDictModule]:
        for i, template in enumerate(templates):
            _core(stacked).member(i, template.module)
        return templates

    # ------------------------------------------------------------------ the loop
    def _rows(self, datasets: list[TensorDictBase], keys, *mask_keys) -> tuple[TensorDictBase, torch.Tensor]:
        """``[K, M_max]`` rows (each seed's valid steps, zero-padded) and each seed's number of rows."""
        flats = [valid_steps(d, *mask_keys) for d in datasets]
        flats = [f.select(*[k for k in keys if k in f.keys(True)]) for f in flats]
        sizes = torch.tensor([f.shape[0] for f in flats])
        longest = int(sizes.max())
        padded = []
        for f in flats:
            if f.shape[0] < longest:
                pad = f[:1].expand(longest - f.shape[0]).clone().zero_()
                f = torch.cat([f, pad], 0)
            padded.append(f)
        return torch.stack(padded, 0).to(self.device), sizes

    def _loop(self, loss_module: nn.Module, rows: TensorDictBase, sizes: torch.Tensor, optimizer, *, steps: int,
              batch_size: int, member_losses, desc: str, lr_schedule: str = "constant") -> list[TrainLog]:
        """``steps`` optimiser steps on the sum of the members' losses; one batch per seed from its own generator."""
        k = len(self.seeds)
        log_every = int(self.cfg["train"]["log_every"])
        generators = [torch.Generator().manual_seed(s) for s in self.seeds]
        member_index = torch.arange(k, device=rows.device)[:, None]
        scheduler = None
        if lr_schedule == "linear":
            scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda i: 1.0 - i / steps)
        logs = [TrainLog() for _ in range(k)]
        forward = torch.compile(loss_module) if self.compile else loss_module
        start = time.perf_counter()
        for step in tqdm(range(steps), desc=f"{desc} x{k}", disable=not self.progress, leave=False, mininterval=1.0):
            index = torch.stack([torch.randint(0, int(n), (batch_size,), generator=g)
                                 for n, g in zip(sizes, generators)]).to(rows.device)  # drawn on the CPU: same batches
            batch = rows[member_index, index].reshape(-1)
            losses = member_losses(forward(batch))  # name -> [K]
            total = sum(v.sum() for v in losses.values())
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            optimizer.step()
            if scheduler is not None:
                scheduler.step()
            if step % log_every == 0 or step == steps - 1:
                for i, log in enumerate(logs):
                    log.history.setdefault("step", []).append(step)
                    for name, values in losses.items():
                        value = float(values[i].detach())
                        log.history.setdefault(name, []).append(value)
                        if self.logger is not None:
                            self.logger.log_scalar(f"{self.method}/seed{self.seeds[i]}/{name}", value, step=step)
        seconds = (time.perf_counter() - start) / k
        for log in logs:
            log.steps, log.seconds = steps, seconds
        return logs

    @staticmethod
    def _per_member(elements: torch.Tensor, k: int) -> torch.Tensor:
        return elements.reshape(k, -1).mean(1)

    # ------------------------------------------------------------------ methods
    def _bc_ensemble(self, datasets=None, *, steps: int | None = None):
        datasets = datasets or self.datasets
        train = self.cfg["train"]
        templates = self._networks(lambda i: make_actor(self.obs_dim, self.action_dim, self.cfg["actor"]))
        actor = self._stack(templates, "actor")
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="The name target_actor_network_params")
            loss = BCLoss(actor, loss_function="l2", reduction="none")
        rows, sizes = self._rows(datasets, [k for k in loss.in_keys], _MASK)
        optimizer = torch.optim.Adam(actor.parameters(), lr=train["lr"], weight_decay=train["weight_decay"])
        k = len(self.seeds)
        logs = self._loop(loss, rows, sizes, optimizer, steps=steps or train["steps"],
                          batch_size=int(train["batch_size"]), desc="bc",
                          member_losses=lambda out: {"loss_bc": self._per_member(out["loss_bc"], k)})
        return self._unstack(actor, templates), logs

    def _train_bc(self):
        return self._bc_ensemble()

    def _bcs(self, datasets=None, *, steps: int | None = None) -> list[TensorDictModule]:
        if self.bc_policies is not None:
            return self.bc_policies
        return self._bc_ensemble(datasets, steps=steps)[0]

    def _train_resampling(self):
        given = [presampled(d, lag) for d, lag in zip(self.datasets, self.lags)]
        if any("sim_state" not in d.keys() for d, done in zip(self.datasets, given) if not done):
            raise ValueError(NO_SIM_STATE_MESSAGE)
        rs, train = self.cfg["resampling"], self.cfg["train"]
        bcs = None if all(given) else self._bcs()
        factory = RolloutEnvFactory(self.env_name, self.env_kwargs)
        annotated: list[TensorDictBase] = [None] * len(self.seeds)

        def resample(i):  # under the seed's torch.manual_seed, before its actor is drawn, as train_policy does
            if given[i]:  # resampled by the caller: trained on as it is
                annotated[i] = self.datasets[i]
                return
            data = IVFinder(lag=self.lags[i])(self.datasets[i].clone())
            annotated[i] = resample_from_iv(
                factory, frozen_copy(bcs[i]).to("cpu"), data, num_samples=rs["num_samples"], seed=self.seeds[i],
                batch_size=rs["batch_size"], memory_budget_mb=rs["memory_budget_mb"],
                action_model=rs["action_model"], conditional=rs["conditional"], progress=self.progress)

        templates = self._networks(lambda i: make_actor(self.obs_dim, self.action_dim, self.cfg["actor"]),
                                   before=resample)
        actor = self._stack(templates, "actor")
        estimator = resampling_estimator(rs["estimator"], self.cfg["actor"]["hidden_sizes"])
        loss = ResamplingIVLoss(actor, estimator=estimator, reduction="none")
        rows, sizes = self._rows(annotated, loss.in_keys, _MASK, IV_MASK_KEY)
        optimizer = torch.optim.Adam(actor.parameters(), lr=train["lr"], weight_decay=train["weight_decay"])
        k = len(self.seeds)
        logs = self._loop(loss, rows, sizes, optimizer, steps=train["steps"], batch_size=int(train["batch_size"]),
                          desc=self.method,
                          member_losses=lambda out: {"loss_actor": self._per_member(out["loss_actor"], k)})
        return self._unstack(actor, templates), logs

    def _train_minimax(self):
        mm, train = self.cfg["minimax"], self.cfg["train"]
        instrument = mm["adversary_instrument"]
        actors = self._networks(lambda i: make_actor(self.obs_dim, self.action_dim, self.cfg["actor"]))
        discriminators = self._networks(
            lambda i: make_discriminator(self.obs_dim, self.action_dim, self.cfg["discriminator"],
                                         instrument=instrument),
            before=lambda i: make_actor(self.obs_dim, self.action_dim, self.cfg["actor"]))  # the actor's draws
        if mm["warm_start"]:  # the given BC policies if they have the actor's architecture, else trained here
            bcs = self.bc_policies
            if bcs is None or not all(_same_architecture(bc, a) for bc, a in zip(bcs, actors)):
                bcs = self._bc_ensemble(steps=mm["warm_start_steps"])[0]
            for actor, bc in zip(actors, bcs):
                actor.load_state_dict(bc.state_dict())
        annotated = [annotate_instrument(d.clone(), lag, instrument=instrument)
                     for d, lag in zip(self.datasets, self.lags)]
        actor = self._stack(actors, "actor")
        discriminator = self._stack(discriminators, "discriminator", record=True)
        loss = MinimaxIVLoss(actor, discriminator, bc_coeff=mm["bc_coeff"], discriminator_penalty=0.0,
                             reduction="none")
        penalty = float(mm["discriminator_penalty"])
        actor_decay, adversary_decay = game_weight_decays(self.cfg)
        optimizer = OptimisticAdam(
            [{"params": list(loss.actor_network_params.values(True, True)), "weight_decay": actor_decay},
             {"params": list(loss.discriminator_network_params.values(True, True)), "weight_decay": adversary_decay}],
            lr=mm["lr"], betas=tuple(mm["betas"]))
        rows, sizes = self._rows(annotated, loss.in_keys, _MASK, IV_MASK_KEY)
        k = len(self.seeds)

        def member_losses(out):
            losses = {"loss_actor": self._per_member(out["loss_actor"], k),
                      "loss_discriminator": self._per_member(out["loss_discriminator"], k)}
            if penalty:  # the Frobenius norm of each seed's batch of adversary outputs, as MinimaxIVLoss's
                critic = _core(discriminator).last_output
                losses["loss_discriminator"] = losses["loss_discriminator"] + penalty * torch.linalg.norm(
                    critic.reshape(k, -1), dim=1)
            return losses

        logs = self._loop(loss, rows, sizes, optimizer, steps=mm["steps"] or train["steps"],
                          batch_size=self._batch_size(), desc=self.method, member_losses=member_losses,
                          lr_schedule=mm["lr_schedule"])
        return self._unstack(actor, actors), logs


def _core(module: TensorDictModule) -> StackedNetwork:
    """The StackedNetwork inside a stacked TensorDictModule (under a ConcatInputs for a state-action adversary)."""
    net = module.module
    return net.net if isinstance(net, ConcatInputs) else net


def _same_architecture(a: nn.Module, b: nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(sa[k].shape == sb[k].shape for k in sa)
