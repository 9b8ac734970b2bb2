"""``MinimaxIVLoss``: the offline instrumental-variable game of C2L* and ResiduIL.

The policy ``pi`` and an adversary ``f`` of the instrument ``z = s_{t-k}`` play

    min_pi max_f  L(pi, f) = E[ 2 (a_t - pi(s_t)) . f(z) - |f(z)|^2 ].

For a fixed ``pi`` the best response is ``f*(z) = E[a_t - pi(s_t) | z]`` and
``L(pi, f*) = E|E[a_t - pi(s_t) | z]|^2``: the game's value is the conditional-moment
violation of the IV restriction ``E[a_t - pi_E(s_t) | z] = 0``, so its equilibrium is the
IV estimate of the expert (Dikkala et al. 2020; Swamy et al. 2022). With ``k`` the lag of a
valid instrument (Stage I) this is C2L*; with ``k = 1`` it is ResiduIL.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives.common import LossModule

__all__ = ["MinimaxIVLoss"]


class MinimaxIVLoss(LossModule):
    r"""Loss of the IV game ``min_pi max_f E[2 (a_t - pi(s_t)) . f(s_{t-k}) - |f(s_{t-k})|^2]``.

    Both players' losses come out of one forward pass, each depending only on its own
    player's parameters (the other player's output is detached in it), so a single
    ``backward()`` of their sum gives each player its own gradient:

    * ``loss_actor = mean 2 (a - pi(s)) . sg[f(z)] + bc_coeff * mean |a - pi(s)|^2``
      (the policy minimises ``L``; the ``-|f|^2`` term does not depend on it);
    * ``loss_discriminator = -mean[2 (a - sg[pi(s)]) . f(z) - |f(z)|^2]
      + discriminator_penalty * ||f(Z)||_F`` (the adversary maximises ``L``, so its loss is
      the negated objective; no ``maximize`` flag is needed in its optimiser).

    Means run over the valid steps (``iv_mask`` and ``("collector", "mask")``) and over the
    action dimensions, as in Swamy et al.'s ResiduIL, so their hyperparameters carry
    over: ``discriminator_penalty=1e-3`` on the Frobenius norm of the batch of adversary
    outputs (which grows with the batch size, as theirs), ``bc_coeff=5e-2``, optimistic
    Adam with ``lr=5e-5, betas=(0, 0.01)`` for both players, batch 128, 5e4 iterations.
    Step both players on the same batch (simultaneous optimistic steps, the paper's
    LearnPolicy*), e.g. one :class:`~c2l_rl.OptimisticAdam` with a parameter group per player.

    Args:
        actor: the policy ``pi``: a TensorDict module with one input key and its predicted
            action at ``"action"`` (or its only output key), e.g. the actor you roll out in
            the env; or a plain ``nn.Module`` mapping observations to actions.
        discriminator: the adversary ``f``: maps an instrument (shaped like an observation)
            to an action-sized vector; a TensorDict module with one input key and one output
            key, or a plain ``nn.Module``.

    Keyword Args:
        bc_coeff: weight of the behavioural-cloning regulariser on the actor. Defaults to 0.
        discriminator_penalty: weight of the Frobenius-norm penalty on the adversary's outputs.
            Defaults to 1e-3 (Swamy et al.).

    The loss feeds the entries named by its keys (see :meth:`set_keys`) to the networks,
    whatever the networks' own input keys are: ``observation`` → actor,
    ``iv_observation`` → discriminator. ``action`` is the demonstrated action ``a_t``;
    ``iv_mask`` (written by :class:`~c2l_rl.IVFinder`) is required; ``mask``
    (``("collector", "mask")``) is used when present. Works on ``[N, T]`` demonstrations
    and on flat ``[M]`` batches (e.g. from a replay buffer).

    Outputs: ``loss_actor``, ``loss_discriminator`` and detached diagnostics
    ``game_value`` (``L`` at the current point), ``residual_mse`` (``mean |a - pi(s)|^2``
    per action dimension, i.e. the BC loss) and ``discriminator_mse`` (``mean |f(z)|^2``).

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from c2l_rl import MinimaxIVLoss, OptimisticAdam
        >>> actor = TensorDictModule(nn.Linear(3, 2), in_keys=["observation"], out_keys=["action"])
        >>> loss = MinimaxIVLoss(actor, nn.Linear(3, 2))
        >>> data = TensorDict(
        ...     observation=torch.randn(4, 10, 3), action=torch.randn(4, 10, 2),
        ...     iv_observation=torch.randn(4, 10, 3), iv_mask=torch.ones(4, 10, dtype=torch.bool),
        ...     batch_size=[4, 10])
        >>> opt = OptimisticAdam([
        ...     {"params": loss.actor_network_params.values(True, True)},
        ...     {"params": loss.discriminator_network_params.values(True, True)}], lr=1e-3, betas=(0, 0.01))
        >>> out = loss(data)
        >>> sorted(out.keys())
        ['discriminator_mse', 'game_value', 'loss_actor', 'loss_discriminator', 'residual_mse']
        >>> (out["loss_actor"] + out["loss_discriminator"]).backward()
        >>> opt.step()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input entries (:meth:`set_keys`).

        Attributes:
            observation: ``s_t``, fed to the actor. Defaults to ``"observation"``.
            action: the demonstrated action ``a_t``. Defaults to ``"action"``.
            iv_observation: the instrument ``s_{t-k}``, fed to the discriminator.
                Defaults to ``"iv_observation"``.
            iv_mask: True where the instrument exists. Defaults to ``"iv_mask"``.
            mask: True on real (non-padded) steps; optional. Defaults to ``("collector", "mask")``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        iv_observation: NestedKey = "iv_observation"
        iv_mask: NestedKey = "iv_mask"
        mask: NestedKey = ("collector", "mask")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_actor", "loss_discriminator", "game_value", "residual_mse", "discriminator_mse"]

    actor_network: TensorDictModule
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    discriminator_network: TensorDictModule
    discriminator_network_params: TensorDictParams
    target_discriminator_network_params: TensorDictParams

    def __init__(
        self,
        actor: nn.Module,
        discriminator: nn.Module,
        *,
        bc_coeff: float = 0.0,
        discriminator_penalty: float = 1e-3,
    ):
        super().__init__()
        _check_coeff("bc_coeff", bc_coeff)
        _check_coeff("discriminator_penalty", discriminator_penalty)
        actor = as_tensordict_network(actor, "actor", "observation", "action")
        discriminator = as_tensordict_network(discriminator, "discriminator", "iv_observation", "iv_critic")
        self._actor_out_key = output_key(actor, "actor", "action")
        self._discriminator_out_key = output_key(discriminator, "discriminator", None)
        self.convert_to_functional(actor, "actor_network")
        self.convert_to_functional(discriminator, "discriminator_network")
        shared = {id(p) for p in self.actor_network_params.values(True, True)} & {
            id(p) for p in self.discriminator_network_params.values(True, True)
        }
        if shared:
            raise ValueError(
                "MinimaxIVLoss: the actor and the discriminator share parameters; the two players "
                "of the game need separate networks."
            )
        self.bc_coeff = float(bc_coeff)
        self.discriminator_penalty = float(discriminator_penalty)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        keys = self.tensor_keys
        return [keys.observation, keys.action, keys.iv_observation, keys.iv_mask, keys.mask]

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes both players' losses on a batch (``[N, T]`` or flat).

        Raises:
            KeyError: if an input entry is missing (the message names the key to set).
            ValueError: on wrong shapes, non-finite inputs, or a batch without valid steps.
        """
        keys = self.tensor_keys
        action = get_entry(tensordict, keys.action, "action", "the demonstrated action a_t")
        obs = get_entry(tensordict, keys.observation, "observation", "s_t")
        iv_obs = get_entry(
            tensordict, keys.iv_observation, "iv_observation",
            "the instrument s_{t-k}; annotate the data with c2l_rl.IVFinder",
        )
        valid = valid_mask(tensordict, keys.iv_mask, keys.mask)
        action = masked_step_tensor(action, valid, "action")
        obs = masked_step_tensor(obs, valid, "observation")
        iv_obs = masked_step_tensor(iv_obs, valid, "iv_observation")

        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            pred = call_network(self.actor_network, obs, self._actor_out_key)
        with self.discriminator_network_params.to_module(self.discriminator_network, preserve_module_state=False):
            critic = call_network(self.discriminator_network, iv_obs, self._discriminator_out_key)
        check_prediction(pred, action, "actor")
        check_prediction(critic, action, "discriminator")

        residual = action - pred
        n_valid = valid.sum()
        da = action.shape[-1]

        def mean(x: torch.Tensor) -> torch.Tensor:  # over valid steps and action dims
            return torch.where(valid.unsqueeze(-1), x, torch.zeros_like(x)).sum() / (n_valid * da)

        loss_actor = mean(2 * residual * critic.detach())
        residual_mse = mean(residual.pow(2))
        if self.bc_coeff:
            loss_actor = loss_actor + self.bc_coeff * residual_mse
        critic_sq = mean(critic.pow(2))
        objective_f = mean(2 * residual.detach() * critic) - critic_sq
        loss_discriminator = -objective_f
        if self.discriminator_penalty:
            masked_critic = torch.where(valid.unsqueeze(-1), critic, torch.zeros_like(critic))
            loss_discriminator = loss_discriminator + self.discriminator_penalty * torch.linalg.norm(masked_critic)
        if not bool(torch.isfinite(loss_actor + loss_discriminator)):
            raise_non_finite({"action": action, "observation": obs, "iv_observation": iv_obs}, valid)
        out = TensorDict(
            loss_actor=loss_actor,
            loss_discriminator=loss_discriminator,
            game_value=objective_f.detach(),
            residual_mse=residual_mse.detach(),
            discriminator_mse=critic_sq.detach(),
        )
        self._clear_weakrefs(tensordict, out, "actor_network_params", "discriminator_network_params")
        return out


# --------------------------------------------------------------------------- helpers
# Shared with c2l_rl.objectives.resampling.


def _check_coeff(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}.")


def as_tensordict_network(module: nn.Module, role: str, default_in: NestedKey, default_out: NestedKey):
    """Wraps a plain module as a TensorDict module; checks a TensorDict module has one input key."""
    if isinstance(module, TensorDictModuleBase):
        if len(module.in_keys) != 1:
            raise ValueError(
                f"The {role} must read exactly one input entry, got in_keys={module.in_keys}. "
                f"Wrap the inputs into one tensor (e.g. with a CatTensors transform) before the {role}."
            )
        return module
    if isinstance(module, nn.Module):
        return TensorDictModule(module, in_keys=[default_in], out_keys=[default_out])
    raise TypeError(f"The {role} must be an nn.Module or a TensorDict module, got {type(module).__name__}.")


def output_key(module: TensorDictModuleBase, role: str, preferred: NestedKey | None) -> NestedKey:
    """The entry holding a network's prediction: ``preferred`` if written, else its only output."""
    out_keys = list(module.out_keys)
    if preferred is not None and preferred in out_keys:
        return preferred
    if len(out_keys) == 1:
        return out_keys[0]
    raise ValueError(
        f"Cannot tell which output of the {role} is its prediction: out_keys={out_keys}"
        + (f" does not contain {preferred!r}" if preferred is not None else "")
        + ". Give it a single output key."
    )


def call_network(module: TensorDictModuleBase, inputs: torch.Tensor, out_key: NestedKey) -> torch.Tensor:
    """Evaluates a one-input TensorDict module on ``inputs`` (any leading batch shape)."""
    if type(module) is TensorDictModule and len(module.out_keys) == 1:
        # A plain wrapper: skip the TensorDict round trip (a large share of a small step).
        return module.module(inputs)
    td = TensorDict({module.in_keys[0]: inputs}, batch_size=inputs.shape[:-1], device=inputs.device)
    return module(td).get(out_key)


def get_entry(tensordict: TensorDictBase, key: NestedKey, name: str, meaning: str) -> torch.Tensor:
    value = tensordict.get(key, default=None)
    if value is None:
        raise KeyError(
            f"The input has no entry {key!r} ({meaning}). Add it, or point the loss to the right "
            f"entry with loss.set_keys({name}=...)."
        )
    return value


def valid_mask(tensordict: TensorDictBase, iv_mask_key: NestedKey, mask_key: NestedKey) -> torch.Tensor:
    """``iv_mask & ("collector", "mask")`` with the tensordict's batch shape; fails on no valid step."""
    shape = tensordict.batch_size
    iv_mask = get_entry(
        tensordict, iv_mask_key, "iv_mask", "True where the instrument exists; annotate the data with c2l_rl.IVFinder"
    )
    masks = {"iv_mask": iv_mask}
    collector_mask = tensordict.get(mask_key, default=None)
    if collector_mask is not None:
        masks["mask"] = collector_mask
    valid = None
    for name, m in masks.items():
        if m.dtype != torch.bool:
            raise ValueError(f"{name} must be a bool tensor, got dtype {m.dtype}.")
        if m.ndim == len(shape) + 1 and m.shape[-1] == 1:
            m = m.squeeze(-1)
        if m.shape != shape:
            raise ValueError(f"{name} must have the batch shape {tuple(shape)}, got {tuple(m.shape)}.")
        valid = m if valid is None else valid & m
    if not bool(valid.any()):
        raise ValueError(
            "The batch has no valid step (iv_mask & collector mask are all False): every step lies "
            "within the lag of its trajectory start or is padding. Check the lag against the "
            "trajectory lengths, or sample larger batches."
        )
    return valid


def masked_step_tensor(x: torch.Tensor, valid: torch.Tensor, name: str) -> torch.Tensor:
    """Checks ``x`` is ``[*batch, dim]`` and zeroes its invalid steps.

    Zeroing matters for the gradients: a NaN in a padded row would otherwise reach the
    weight gradients through ``0 * NaN`` even though the loss itself masks that row.
    """
    if x.ndim != valid.ndim + 1 or x.shape[: valid.ndim] != valid.shape:
        raise ValueError(
            f"{name} must have shape [*batch, dim] with batch {tuple(valid.shape)}, got {tuple(x.shape)}."
        )
    return torch.where(valid.unsqueeze(-1), x, torch.zeros((), dtype=x.dtype, device=x.device))


def raise_non_finite(inputs: dict[str, torch.Tensor], valid: torch.Tensor) -> None:
    """Names the input with NaN/inf entries on valid steps, or blames the networks."""
    for name, x in inputs.items():
        bad = ~torch.isfinite(x).all(-1) & valid
        if bool(bad.any()):
            raise ValueError(
                f"{name} has NaN or inf entries on {int(bad.sum())} valid steps; clean the data "
                "(or mask those steps) before training."
            )
    raise ValueError(
        "The loss is not finite although the inputs are: a network produced NaN/inf (diverged "
        "training? try a smaller learning rate)."
    )


def check_prediction(pred: torch.Tensor, action: torch.Tensor, role: str) -> None:
    if pred.shape != action.shape:
        raise ValueError(
            f"The {role} output has shape {tuple(pred.shape)} but the actions have shape "
            f"{tuple(action.shape)}: it must output one action-sized vector per step."
        )
