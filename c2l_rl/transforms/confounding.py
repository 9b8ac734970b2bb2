"""``ConfoundingNoise``: k-TCN confounding of a demonstrator's actions, as a TorchRL transform.

The demonstrator commands

    ``a_t = pi(s_t) + sum_{j=0}^{d-1} c_j u_{t-j} + e_t``

where the confounders ``u_t`` are drawn i.i.d. every step and each one persists
for ``d`` actions (``d = 2`` is the TCN model of Swamy et al. 2022), and ``e_t``
is optional independent action noise. The env then executes the action clipped
to its bounds. Every step records, at the root of the step's tensordict (the
same row as ``"observation"`` ``s_t``):

==========================  ==================================================
``"action"``                commanded action ``a_t`` (before clipping)
``"executed_action"``       ``a_t`` clipped to the action bounds (what the
                            simulator executed)
``"expert_action"``         the clean policy action ``pi(s_t)``
``"confounder"``            ``u_t`` (``[..., 1]``, or ``[..., da]`` when
                            ``shared=False``)
``"confounding_noise"``     ``sum_j c_j u_{t-j} + e_t``
``"confounder_history"``    ``[u_t, u_{t-1}, ..., u_{t-d+1}]`` (``[..., d, 1]``)
==========================  ==================================================

Use it like any TorchRL transform; each of these records every key:

* ``TransformedEnv(env, ConfoundingNoise(...))``, also when ``env`` is itself a
  ``TransformedEnv`` (e.g. from :func:`c2l_rl.make_env`, which TorchRL then merges
  into one :class:`~torchrl.envs.Compose`), ``env.append_transform(...)``, or
  last in a ``Compose``;
* driven by a collector (:class:`~torchrl.collectors.Collector`,
  ``MultiSyncCollector`` with a confounded env per worker), ``env.rollout`` (every
  mode), ``env.step_and_maybe_reset``, or ``env.step`` on the tensordict returned by
  ``env.reset()`` / ``step_and_maybe_reset``;
* on the outer env of ``SerialEnv``/``ParallelEnv`` (batched history, partial resets)
  and under further wrapping ``TransformedEnv`` layers.

A manual loop that builds each step's input itself (``td = step_mdp(env.step(td))``)
needs the transform as the env's own transform,
``TransformedEnv(env, ConfoundingNoise(...), auto_unwrap=False)`` (what
:func:`c2l_rl.envs.confounded.make_confounded_env` builds); inside a ``Compose``
such a loop is refused at its next step with an error saying so, never silently
left without its records.

How it works. TorchRL hands inverse transforms a *copy* of the step's root
tensordict, so writing the records there would not reach the stored row:

* **pre-drawn confounders as env state.** The confounder history is the
  transform's env state: an observation declared in the state spec too (like
  :class:`~torchrl.envs.StepCounter`'s count). At reset and after every step the
  transform draws the next confounder, so at time ``t`` the root already holds
  ``[u_t, ..., u_{t-d+1}]``; the history survives partial resets (only the reset
  rows get a fresh one), batched envs and replay buffers. A fresh history holds
  ``d`` i.i.d. draws, ``u_0`` and the pre-episode ``u_{-1}, ..., u_{-(d-1)}``, so
  the noise is stationary from ``t = 0``.
* **the step** computes the noise from the history (drawing ``e_t``) and sends
  ``clip(pi(s_t) + noise_t)`` to the wrapped env.
* **the records** go into the stored row itself: the transform keeps a reference
  to the root tensordict it handed out last (the reset output, or the next-step
  tensordict of ``step_and_maybe_reset``), recognises it behind TorchRL's copy by
  the identity of its ``"action"`` and ``"confounder_history"`` tensors, and
  writes there; as the env's own transform its :meth:`inv` also receives the
  caller's tensordict directly. Otherwise the post-step hook of
  :meth:`~torchrl.envs.EnvBase.step_and_maybe_reset` (collectors, rollouts)
  writes them.
* **specs.** The records are declared in the env's ``full_state_spec`` (root
  entries), so ``env.fake_tensordict()`` of the env and of any env wrapping it
  holds them, which is what collectors preallocate their batches from.

Placement with batched envs: put the transform on the **outer** env,
``TransformedEnv(ParallelEnv(n, make_env_fn), ConfoundingNoise(...))``. Inside a
``SerialEnv``/``ParallelEnv`` worker it could not reach the parent's stored row,
so the batched env refuses it at construction with an error that says so. Each
worker of a ``MultiSyncCollector`` runs its own collector, so there a confounded
env built by the env factory works (give each factory its own ``seed``).

Offline (a replay buffer, or calling the transform on a tensordict) the
transform is the identity: the confounding is part of the recorded data and is
never re-drawn, so sampled batches keep every recorded key unchanged.

Seeding: ``TransformedEnv.set_seed`` seeds the wrapped env only (torchrl hands
transforms no seed). With an integer ``seed`` (or :meth:`set_seed`) the confounders
have their own stream. With ``seed=None`` every full reset draws the stream's seed
from torch's global generator, as torchrl's random transforms do, so torchrl's
idiom ``torch.manual_seed(s); env.set_seed(s)`` reproduces the confounders of the
episodes that follow, on the same env or a fresh one.
"""
from __future__ import annotations

import copy
import math
import weakref
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, TensorSpec, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Compose, Transform

from c2l_rl.noise import sample_noise, validate_distribution
from c2l_rl.validation import check_int, check_seed

__all__ = [
    "CONFOUNDER_HISTORY_KEY",
    "CONFOUNDER_KEY",
    "CONFOUNDING_NOISE_KEY",
    "EXECUTED_ACTION_KEY",
    "EXPERT_ACTION_KEY",
    "RECORD_KEYS",
    "ConfoundingNoise",
]

EXPERT_ACTION_KEY = "expert_action"
EXECUTED_ACTION_KEY = "executed_action"
CONFOUNDER_KEY = "confounder"
CONFOUNDING_NOISE_KEY = "confounding_noise"
CONFOUNDER_HISTORY_KEY = "confounder_history"

#: The root entries every step records (besides the commanded ``"action"``).
RECORD_KEYS = (EXPERT_ACTION_KEY, EXECUTED_ACTION_KEY, CONFOUNDER_KEY, CONFOUNDING_NOISE_KEY)

# Tag mixed into the seed so that the confounder stream never equals an env's
# ``default_rng(seed)`` stream when both are given the same integer seed.
_STREAM_TAG = 0xC0F0
# Steps of confounders drawn per generator call.
_BLOCK_STEPS = 64

_UNRECORDED_STEP = (
    "ConfoundingNoise could not record the previous step: it sits inside a Compose (e.g. after "
    "env.append_transform, or TransformedEnv(env, ConfoundingNoise(...)) on an env that is already a "
    "TransformedEnv, like c2l_rl.make_env's), and env.step() was called on a tensordict the transform "
    "never handed out, so that step's commanded 'action', 'expert_action', 'executed_action', "
    "'confounder' and 'confounding_noise' were not written into it. Inside a Compose the records reach "
    "collectors, env.rollout, env.step_and_maybe_reset, and env.step on the tensordict returned by "
    "env.reset() or step_and_maybe_reset(). For a manual loop that builds its own step inputs (e.g. "
    "step_mdp), make the transform the env's own: TransformedEnv(env, ConfoundingNoise(...), "
    "auto_unwrap=False), or build the env with c2l_rl.envs.confounded.make_confounded_env."
)


class _StepRecords(NamedTuple):
    policy_action: torch.Tensor
    commanded: torch.Tensor
    executed: torch.Tensor
    noise: torch.Tensor
    confounder: torch.Tensor


def _set(tensordict: TensorDictBase, key: str, value: torch.Tensor) -> None:
    # The per-step records are derived from entries of the same tensordict (right batch
    # size and device), so the hot path skips TensorDict.set's validation.
    tensordict._set_str(key, value, validated=True, inplace=False)


def _get(tensordict: TensorDictBase, key: str) -> torch.Tensor | None:
    # A root string key: the hot path skips TensorDict.get's key parsing.
    return tensordict._get_str(key, None)


def _finite_nonnegative(name: str, value) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number >= 0, got {value!r}.") from None
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value}.")
    return value


class ConfoundingNoise(Transform):
    """Adds k-TCN confounding noise to the actions and records it (see the module docstring).

    Args:
        duration: ``d >= 1``, the number of consecutive actions each confounder
            acts on (``d = 2``: Swamy et al.'s TCN; the paper's default is 3).

    Keyword Args:
        distribution: distribution of ``u`` (one of :data:`c2l_rl.noise.DISTRIBUTIONS`).
        scale: standard deviation of ``u`` (with ``standardize=True``).
        weights: the coefficients ``c_0, ..., c_{d-1}`` (default all ones).
            Swamy et al.'s LunarLander noise ``0.1 u_t + 8 u_{t-1}`` is
            ``duration=2, weights=(0.1, 8.0), scale=0.5``.
        distribution_params: shape parameters overriding
            :data:`c2l_rl.noise.DEFAULT_SHAPE_PARAMS`.
        action_noise_scale: standard deviation of the independent noise ``e_t``
            (0 turns it off).
        action_noise_distribution: distribution of ``e_t``.
        action_noise_params: shape parameters of ``e_t``'s distribution.
        standardize: centre and scale both distributions to mean 0, variance 1
            before multiplying by the scales.
        shared: one confounder shared by all action dimensions (default), or one
            per dimension.
        seed: seed of the confounder generator (a non-negative int; ``None`` follows torch's global
            generator, drawing the stream's seed at every full reset: see the module's Seeding note).
        action_key: the env's action key.

    Raises:
        ValueError: for ``duration < 1``, an unknown distribution, a negative or
            non-finite scale, weights of the wrong length or non-finite weights.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from c2l_rl import make_env, ConfoundingNoise
        >>> base = make_env("Linear", seed=0)
        >>> cn = ConfoundingNoise(3, distribution="laplace", scale=0.5, seed=0)
        >>> env = TransformedEnv(base, cn, auto_unwrap=False)  # or merged into base's Compose: same records
        >>> td = env.rollout(5, base.base_env.expert_policy())
        >>> td["confounder_history"].shape
        torch.Size([5, 3, 1])
        >>> bool(torch.allclose(td["action"] - td["expert_action"], td["confounding_noise"]))
        True
        >>> bool((td["executed_action"] == td["action"]).all())  # the Linear env is unbounded
        True
    """

    def __init__(
        self,
        duration: int = 2,
        *,
        distribution: str = "normal",
        scale: float = 1.0,
        weights: Sequence[float] | None = None,
        distribution_params: dict | None = None,
        action_noise_scale: float = 0.0,
        action_noise_distribution: str = "normal",
        action_noise_params: dict | None = None,
        standardize: bool = True,
        shared: bool = True,
        seed: int | None = None,
        action_key: str = "action",
    ):
        duration = check_int("duration (the number of actions a confounder acts on)", duration, minimum=1)
        if not isinstance(distribution, str):
            raise ValueError(f"distribution must be a string, got {distribution!r}.")
        self._dist_params = validate_distribution(distribution, distribution_params)
        if not isinstance(action_noise_distribution, str):
            raise ValueError(f"action_noise_distribution must be a string, got {action_noise_distribution!r}.")
        self._action_noise_params = validate_distribution(action_noise_distribution, action_noise_params)
        scale = _finite_nonnegative("scale", scale)
        action_noise_scale = _finite_nonnegative("action_noise_scale", action_noise_scale)
        if weights is None:
            weights = [1.0] * duration
        try:
            weights = [float(w) for w in weights]
        except (TypeError, ValueError):
            raise ValueError(f"weights must be a sequence of {duration} numbers, got {weights!r}.") from None
        if len(weights) != duration:
            raise ValueError(
                f"weights must have one coefficient per lag of the confounder, i.e. length duration={duration}; "
                f"got {len(weights)} ({weights}). Pass weights=None for all ones."
            )
        if not all(math.isfinite(w) for w in weights):
            raise ValueError(f"weights must be finite, got {weights}.")
        if not isinstance(action_key, str):
            raise ValueError(f"action_key must be a string (a root key), got {action_key!r}.")
        super().__init__(in_keys=[], out_keys=[])
        self.duration = duration
        self.distribution = distribution
        self.scale = scale
        self.weights = tuple(weights)
        self.action_noise_scale = action_noise_scale
        self.action_noise_distribution = action_noise_distribution
        self.standardize = bool(standardize)
        self.shared = bool(shared)
        self.action_key = action_key
        self._clear_runtime_state()
        self.set_seed(seed)

    def _clear_runtime_state(self) -> None:
        # Per-step state lives in __dict__ directly: nn.Module.__setattr__ costs ~10 us a call.
        self.__dict__.update(
            _action_spec_cache=None,  # (action_dim, (low, high) or None), read from the specs
            _mixing=None,  # see _mixing_matrix
            _next_root=None,  # weakref to the root tensordict handed out last (reset / step_mdp output)
            _pending=None,  # (records, strict) of a step whose stored row is not written yet
            _confounder_of=(None, None),  # (history written by the last step, its u_t)
        )

    # ------------------------------------------------------------ config / seeding
    @property
    def config(self) -> dict:
        """The constructor arguments (without ``seed``), e.g. for a dataset's metadata."""
        return {
            "duration": self.duration,
            "distribution": self.distribution,
            "scale": self.scale,
            "weights": list(self.weights),
            "distribution_params": dict(self._dist_params),
            "action_noise_scale": self.action_noise_scale,
            "action_noise_distribution": self.action_noise_distribution,
            "action_noise_params": dict(self._action_noise_params),
            "standardize": self.standardize,
            "shared": self.shared,
            "action_key": self.action_key,
        }

    def set_seed(self, seed: int | None) -> None:
        """Reseeds the confounder generator.

        ``None``: the generator follows torch's global generator (a seed drawn from it now and at every
        full reset), so ``torch.manual_seed`` reproduces the confounders.
        """
        seed = check_seed(seed)
        self.__dict__["_follows_torch"] = seed is None
        self._seed_stream(seed)

    def _seed_stream(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.randint(0, 2**62, ()).item())
        self.seed = seed
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, _STREAM_TAG]))
        self.__dict__.update(_block=None, _block_index=0, _block_shape=None)

    def clone(self) -> ConfoundingNoise:
        """A detached copy with its own generator (continuing from the same state)."""
        out = super().clone()
        out._rng = copy.deepcopy(self._rng)
        out._clear_runtime_state()
        return out

    def set_container(self, container) -> None:
        super().set_container(container)
        self._clear_runtime_state()

    def reset_parent(self) -> None:
        super().reset_parent()
        self._clear_runtime_state()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(duration={self.duration}, distribution={self.distribution!r}, "
            f"scale={self.scale}, weights={list(self.weights)}, action_noise_scale={self.action_noise_scale}, "
            f"shared={self.shared}, seed={self.seed})"
        )

    # ------------------------------------------------------------------ drawing
    def _confounder_dim(self, action_dim: int) -> int:
        return 1 if self.shared else action_dim

    def _draw(self, shape, distribution, params, scale) -> torch.Tensor:
        x = sample_noise(self._rng, distribution, tuple(shape), standardize=self.standardize, params=params)
        return torch.from_numpy((x * scale).astype(np.float32))

    def _draw_confounders(self, shape) -> torch.Tensor:
        if self.scale == 0:
            return torch.zeros(tuple(shape), dtype=torch.float32)
        return self._draw(shape, self.distribution, self._dist_params, self.scale)

    def _next_confounders(self, shape: torch.Size) -> tuple[torch.Tensor, torch.Tensor]:
        """One step's new confounders ``u`` (``shape``) and ``u.unsqueeze(-2)``, drawn in blocks of steps."""
        state = self.__dict__
        steps, index = state["_block"], state["_block_index"]
        if steps is None or index == len(steps) or state["_block_shape"] != shape:
            block = self._draw_confounders((_BLOCK_STEPS, *shape))  # one generator call per block
            steps = tuple(zip(block.unbind(0), block.unsqueeze(-2).unbind(0)))
            state["_block"], state["_block_shape"], index = steps, shape, 0
        state["_block_index"] = index + 1
        return steps[index]

    def _noise_from_history(self, history: torch.Tensor, action_dim: int) -> torch.Tensor:
        """``sum_j c_j u_{t-j}`` (broadcast to the action dims) plus a fresh ``e_t``."""
        mixing = self.__dict__["_mixing"]
        if mixing is None or mixing.shape[-1] != action_dim or mixing.device != history.device:
            mixing = self._mixing_matrix(history.shape[-1], action_dim).to(history.device)
            self.__dict__["_mixing"] = mixing
        noise = history.flatten(-2) @ mixing  # one matmul: [..., d*m] @ [d*m, da]
        if self.action_noise_scale > 0:
            e = self._draw(noise.shape, self.action_noise_distribution, self._action_noise_params,
                           self.action_noise_scale).to(noise.device)
            noise = noise + e
        return noise

    def _mixing_matrix(self, m: int, action_dim: int) -> torch.Tensor:
        """``M`` with ``history.flatten(-2) @ M = sum_j c_j u_{t-j}`` on every action dim."""
        weights = torch.tensor(self.weights, dtype=torch.float32)
        if m == 1:
            return weights[:, None].expand(self.duration, action_dim).clone()
        eye = torch.eye(action_dim, dtype=torch.float32)
        return (weights[:, None, None] * eye).reshape(self.duration * action_dim, action_dim)

    # ---------------------------------------------------------------- env specs
    def _remember_action_spec(self, spec: TensorSpec) -> int:
        """Validates the env's action spec and caches its size and bounds; returns the action dim."""
        if spec.ndim < 1:
            raise ValueError(
                f"ConfoundingNoise needs a vector action of shape [*batch, action_dim]; "
                f"the env's {self.action_key!r} spec has shape {tuple(spec.shape)}."
            )
        bounds = (spec.space.low, spec.space.high) if isinstance(spec, Bounded) else None
        self.__dict__["_action_spec_cache"] = (int(spec.shape[-1]), bounds)
        return int(spec.shape[-1])

    def _action_dim(self) -> int:
        cache = self.__dict__["_action_spec_cache"]
        if cache is None:
            return self._remember_action_spec(self.parent.full_action_spec[self.action_key])
        return cache[0]

    def _history_spec(self, batch, action_dim: int, device) -> Unbounded:
        m = self._confounder_dim(action_dim)
        return Unbounded(shape=(*batch, self.duration, m), dtype=torch.float32, device=device)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        action_dim = self._remember_action_spec(self.parent.full_action_spec[self.action_key])
        observation_spec[CONFOUNDER_HISTORY_KEY] = self._history_spec(
            observation_spec.shape, action_dim, observation_spec.device
        )
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        input_spec = input_spec.clone()
        if self.action_key not in input_spec["full_action_spec"].keys():
            raise ValueError(
                f"ConfoundingNoise(action_key={self.action_key!r}): the env has no such action; its actions "
                f"are {list(input_spec['full_action_spec'].keys(True, True))}."
            )
        action_spec = input_spec["full_action_spec"][self.action_key]
        action_dim = self._remember_action_spec(action_spec)
        if input_spec["full_state_spec"] is None:
            input_spec["full_state_spec"] = Composite(shape=input_spec.shape, device=input_spec.device)
        state_spec = input_spec["full_state_spec"]
        batch, device = input_spec.shape, input_spec.device
        state_spec[CONFOUNDER_HISTORY_KEY] = self._history_spec(batch, action_dim, device)
        # The records are root entries of every step: declaring them makes every
        # fake_tensordict (the one collectors preallocate from) hold them, however the env is wrapped.
        unbounded = Unbounded(shape=action_spec.shape, dtype=action_spec.dtype, device=action_spec.device)
        state_spec[EXPERT_ACTION_KEY] = unbounded.clone()
        state_spec[EXECUTED_ACTION_KEY] = action_spec.clone()
        state_spec[CONFOUNDING_NOISE_KEY] = unbounded.clone()
        state_spec[CONFOUNDER_KEY] = Unbounded(
            shape=(*batch, self._confounder_dim(action_dim)), dtype=torch.float32, device=device
        )
        return input_spec

    def _check_batched_worker_compat(self) -> None:
        raise RuntimeError(
            "ConfoundingNoise cannot live inside a SerialEnv/ParallelEnv worker: it rewrites the stored "
            "'action' (commanded), 'expert_action', 'executed_action', 'confounder' and 'confounding_noise' "
            "of each step, and a batched env only returns the worker's ('next', ...) entries to the parent. "
            "Put it on the OUTER env instead, e.g. TransformedEnv(ParallelEnv(n, make_env_fn), "
            "ConfoundingNoise(...)) (the confounder history is batched and partial resets are handled there)."
        )

    # ------------------------------------------------------------------ helpers
    def _env(self) -> EnvBase | None:
        """The env this transform is attached to, or None offline (no env, replay buffer)."""
        ref = self.__dict__.get("_container")
        container = ref() if ref is not None else None
        while isinstance(container, Compose):
            ref = container.__dict__.get("_container")
            container = ref() if ref is not None else None
        return container if isinstance(container, EnvBase) else None

    def _clip(self, commanded: torch.Tensor) -> torch.Tensor:
        if self.__dict__["_action_spec_cache"] is None:
            self._action_dim()
        bounds = self.__dict__["_action_spec_cache"][1]
        if bounds is None:
            return commanded  # unbounded: executed is commanded (the same tensor)
        low, high = bounds
        if low.device != commanded.device:
            low, high = low.to(commanded.device), high.to(commanded.device)
        return torch.clamp(commanded, low, high)

    def _history(self, tensordict: TensorDictBase) -> torch.Tensor:
        history = _get(tensordict, CONFOUNDER_HISTORY_KEY)
        if history is None:
            raise RuntimeError(
                f"ConfoundingNoise: no {CONFOUNDER_HISTORY_KEY!r} in the tensordict passed to step(). "
                "Reset the env first (env.reset()) and step from the tensordict it returns (or the one "
                "step_mdp / step_and_maybe_reset returns)."
            )
        return history

    def _compute(self, tensordict: TensorDictBase) -> _StepRecords:
        """The step's records (draws ``e_t``)."""
        history = self._history(tensordict)
        policy_action = _get(tensordict, self.action_key)
        if policy_action is None:
            raise RuntimeError(f"ConfoundingNoise: no {self.action_key!r} in the tensordict passed to step().")
        noise = self._noise_from_history(history, policy_action.shape[-1])
        commanded = policy_action + noise
        cached_history, confounder = self.__dict__["_confounder_of"]
        if cached_history is not history:
            confounder = history[..., 0, :]
        return _StepRecords(policy_action, commanded, self._clip(commanded), noise, confounder)

    def _write(self, root: TensorDictBase, records: _StepRecords) -> None:
        _set(root, EXPERT_ACTION_KEY, records.policy_action)
        _set(root, EXECUTED_ACTION_KEY, records.executed)
        _set(root, CONFOUNDER_KEY, records.confounder)
        _set(root, CONFOUNDING_NOISE_KEY, records.noise)
        _set(root, self.action_key, records.commanded)

    def _handed_out_root(self, tensordict: TensorDictBase) -> TensorDictBase | None:
        """The root tensordict this step's input was copied from, if the transform handed it out.

        TorchRL's copies share the tensors of the original, so the original is the
        tensordict handed out last whose action and confounder history are the very
        tensors of ``tensordict``.
        """
        ref = self.__dict__["_next_root"]
        root = ref() if ref is not None else None
        if root is None or root is tensordict:
            return root
        action = _get(tensordict, self.action_key)
        if (
            action is not None
            and _get(root, self.action_key) is action
            and _get(root, CONFOUNDER_HISTORY_KEY) is _get(tensordict, CONFOUNDER_HISTORY_KEY)
        ):
            return root
        return None

    def _check_recorded(self) -> None:
        pending = self.__dict__["_pending"]
        if pending is not None:
            self.__dict__["_pending"] = None
            if pending[1]:
                raise RuntimeError(_UNRECORDED_STEP)

    def _record(self, tensordict: TensorDictBase, *, direct: bool) -> _StepRecords:
        """Computes the step's records and writes them into the stored row where it can be reached."""
        self._check_recorded()
        records = self._compute(tensordict)
        root = self._handed_out_root(tensordict)
        if root is not None:
            self._write(root, records)
        elif direct:
            # As the env's own transform, ``tensordict`` is the caller's (or, under a further
            # wrapper, that wrapper's copy: the post-step hook then writes the stored row).
            self._write(tensordict, records)
            self.__dict__["_pending"] = (records, False)
        else:
            self.__dict__["_pending"] = (records, True)
        return records

    # ------------------------------------------------------------- env hooks
    def inv(self, tensordict: TensorDictBase) -> TensorDictBase:
        # TransformedEnv._step calls this (no copy) when this transform is the env's own
        # transform; inside a Compose, Compose.inv copies and calls _inv_call instead.
        if self._env() is None:
            return tensordict  # offline (replay buffer extend): the identity
        records = self._record(tensordict, direct=True)
        wrapped_input = tensordict.copy()  # the wrapped env reads the executed action
        _set(wrapped_input, self.action_key, records.executed)
        return wrapped_input

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        # Inside a Compose: ``tensordict`` is already a copy of the caller's.
        if self._env() is None:
            return tensordict
        records = self._record(tensordict, direct=False)
        _set(tensordict, self.action_key, records.executed)
        return tensordict

    def _post_step_mdp_hooks(self, tensordict: TensorDictBase, tensordict_: TensorDictBase):
        state = self.__dict__
        pending = state["_pending"]
        state["_pending"] = None
        if pending is not None:
            records, strict = pending
            action = _get(tensordict, self.action_key)
            if action is records.policy_action:
                self._write(tensordict, records)
            elif action is not records.commanded and strict:
                raise RuntimeError(
                    "ConfoundingNoise could not match the stored row to the step: its 'action' is not the "
                    "action the transform received. Inside a Compose, ConfoundingNoise must come after every "
                    "transform that changes the action (no other inverse transform may run before it), and "
                    "the env must be stepped on the tensordict the policy wrote into."
                )
        state["_next_root"] = weakref.ref(tensordict_)
        return tensordict, tensordict_

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._check_recorded()
        batch = tensordict_reset.batch_size
        shape = (self.duration, self._confounder_dim(self._action_dim()))
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        mask = None
        if reset is not None and len(batch) > 0:
            mask = reset.reshape(*batch, -1).any(-1)
            if bool(mask.all()):
                mask = None
        if mask is None:
            if self.__dict__["_follows_torch"]:
                self._seed_stream(None)
            history = self._draw_confounders((*batch, *shape)).to(tensordict_reset.device)
        else:
            # Partial reset: only the reset rows get a fresh history. The rows that go on
            # keep theirs; when the caller did not pass it (maybe_reset hands _reset only),
            # TorchRL restores them from the root tensordict after the reset.
            previous = tensordict.get(CONFOUNDER_HISTORY_KEY, None)
            if previous is None:
                history = torch.zeros((*batch, *shape), dtype=torch.float32, device=tensordict_reset.device)
            else:
                history = previous.clone()
            n = int(mask.sum())
            if n:
                history[mask] = self._draw_confounders((n, *shape)).to(history.device)
        tensordict_reset.set(CONFOUNDER_HISTORY_KEY, history)
        if reset is None:
            # A full reset (env.reset()): its output is the next root the caller steps. Partial
            # resets (maybe_reset) are merged into the root the post-step hook already saw.
            self.__dict__["_next_root"] = weakref.ref(tensordict_reset)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        history = self._history(tensordict)
        u, u_row = self._next_confounders(history.shape[:-2] + history.shape[-1:])
        if u.device != history.device:
            u, u_row = u.to(history.device), u_row.to(history.device)
        if self.duration == 1:
            new_history = u_row.clone()
        else:
            new_history = torch.cat([u_row, history[..., :-1, :]], dim=-2)
        stepped = _get(tensordict, "_step")
        if stepped is not None and not bool(stepped.all()):
            keep = ~stepped.reshape(history.shape[:-2])  # rows that did not step keep their history
            new_history[keep] = history[keep]
        else:
            self.__dict__["_confounder_of"] = (new_history, u)  # saves _compute an indexing op
        _set(next_tensordict, CONFOUNDER_HISTORY_KEY, new_history)
        return next_tensordict

    # ---------------------------------------------------------------- offline
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Offline use (replay buffer, recorded data): the identity.

        The confounding is part of the recorded data (``action``,
        ``expert_action``, ``confounding_noise``, ...); it is never re-drawn,
        so sampled batches come back unchanged.
        """
        return tensordict
