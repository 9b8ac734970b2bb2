"""``ResamplingIVLoss``: regress demonstrated actions on simulator-resampled states (C2L, DoubIL).

:func:`c2l_rl.resample_from_iv` restores the simulator at the instrument ``s_{t-k}`` and
rolls the BC policy ``k`` steps forward, ``S`` times, giving states ``s~_t`` that share
``s_{t-k}`` with the recorded ``s_t`` but none of the confounders that drove the recorded
actions in between. This loss fits the policy to the demonstrated ``a_t`` on them.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives.common import LossModule

from c2l_rl.objectives.minimax import (
    as_tensordict_network,
    call_network,
    get_entry,
    masked_step_tensor,
    output_key,
    raise_non_finite,
    valid_mask,
)

__all__ = ["ResamplingIVLoss"]


class ResamplingIVLoss(LossModule):
    r"""Fits ``pi`` to demonstrated actions on resampled states ``s~_t ~ P(s_t | s_{t-k})``.

    Two estimators:

    * ``double_sample=False`` (C2L as written in the paper): the mean squared error
      ``E|a_t - pi(s~_t)|^2`` over every resampled state. Its minimiser is
      ``E[a_t | s~_t]``, not the expert: the rollout noise in ``s~_t`` acts as
      errors-in-variables and shrinks the fit (for a linear policy, an attenuated gain), the
      more so the noisier the ``k``-step rollouts.
    * ``double_sample=True`` (DoubIL's estimator): the ``S`` samples of each step are split into
      two independent halves with mean residuals ``r_1, r_2`` (``r = pi(s~_t) - a_t``), and
      the loss is ``E[r_1 . r_2]``, an unbiased estimate of
      ``E|E[pi(s~_t) | s_{t-k}] - a_t|^2``: the conditional-moment IV objective, whose
      minimiser satisfies ``E[a_t - pi(s~_t) | s_{t-k}] = 0``. Needs ``S >= 2``. A batch value
      can be negative; gradients flow through both halves.

    Means run over the valid steps (``iv_mask`` and ``("collector", "mask")``), the samples
    and the action dimensions.

    What the rollouts must get right: the IV restriction holds for ``s~_t`` only if their law
    given ``s_{t-k}`` is the demonstrations' ``P(s_t | s_{t-k})``. One step of the BC policy
    (``k = 1``, DoubIL) reproduces its conditional mean exactly in linear systems, since BC
    estimates ``E[a_{t-1} | s_{t-1}]``. For ``k >= 2`` (C2L) the later rollout actions
    ``pi_1(s~)`` miss the part of the demonstrated actions that the persisting confounders
    explain from ``s_{t-k}``, which leaves a bias that depends on the system: on the ``Linear``
    env it ranges from about 0.07x BC's error (``system_seed=1``) to 0.35-0.8x
    (``system_seed=0``, depending on the confounder weights), where the minimax estimate
    (:class:`~c2l_rl.MinimaxIVLoss`, C2L*) has none (see ``tests/objectives/test_ground_truth.py``).

    Args:
        actor: the policy: a TensorDict module with one input key and its prediction at
            ``"action"`` (or its only output key), or a plain ``nn.Module``.

    Keyword Args:
        double_sample: use the double-sample estimator (see above). Defaults to ``False``.

    Input entries (rename with :meth:`set_keys`): ``action`` (``[*B, da]``),
    ``resampled_observation`` (``[*B, S, ds]``, fed to the actor whatever its input key),
    ``iv_mask`` (``[*B]``, required), ``mask`` (``("collector", "mask")``, optional).
    Outputs ``loss_actor`` and the detached ``resampled_mse`` (the ``double_sample=False``
    loss, for monitoring).

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict import TensorDict
        >>> from c2l_rl import ResamplingIVLoss
        >>> loss = ResamplingIVLoss(nn.Linear(3, 2), double_sample=True)
        >>> data = TensorDict(
        ...     action=torch.randn(4, 10, 2), resampled_observation=torch.randn(4, 10, 2, 3),
        ...     iv_mask=torch.ones(4, 10, dtype=torch.bool), batch_size=[4, 10])
        >>> loss(data)["loss_actor"].shape
        torch.Size([])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input entries (:meth:`set_keys`).

        Attributes:
            action: the demonstrated action ``a_t``. Defaults to ``"action"``.
            resampled_observation: ``S`` resampled states per step, ``[*B, S, ds]``.
                Defaults to ``"resampled_observation"``.
            iv_mask: True where the instrument (and so the resampled states) exists.
                Defaults to ``"iv_mask"``.
            mask: True on real steps; optional. Defaults to ``("collector", "mask")``.
        """

        action: NestedKey = "action"
        resampled_observation: NestedKey = "resampled_observation"
        iv_mask: NestedKey = "iv_mask"
        mask: NestedKey = ("collector", "mask")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_actor", "resampled_mse"]

    actor_network: TensorDictModule
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(self, actor: nn.Module, *, double_sample: bool = False):
        super().__init__()
        actor = as_tensordict_network(actor, "actor", "observation", "action")
        self._actor_out_key = output_key(actor, "actor", "action")
        self.convert_to_functional(actor, "actor_network")
        self.double_sample = bool(double_sample)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        keys = self.tensor_keys
        return [keys.action, keys.resampled_observation, keys.iv_mask, keys.mask]

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes the actor's loss on a batch (``[N, T]`` or flat).

        Raises:
            KeyError: if an input entry is missing.
            ValueError: on wrong shapes, too few samples for the double-sample estimator,
                non-finite inputs, or a batch without valid steps.
        """
        keys = self.tensor_keys
        action = get_entry(tensordict, keys.action, "action", "the demonstrated action a_t")
        resampled = get_entry(
            tensordict, keys.resampled_observation, "resampled_observation",
            "states resampled from the instrument; create them with c2l_rl.resample_from_iv",
        )
        valid = valid_mask(tensordict, keys.iv_mask, keys.mask)
        action = masked_step_tensor(action, valid, "action")
        if resampled.ndim != valid.ndim + 2 or resampled.shape[: valid.ndim] != valid.shape:
            raise ValueError(
                f"resampled_observation must have shape [*batch, S, ds] with batch {tuple(valid.shape)}, "
                f"got {tuple(resampled.shape)}."
            )
        num_samples = resampled.shape[-2]
        if self.double_sample and num_samples < 2:
            raise ValueError(
                f"The double-sample estimator needs at least 2 resampled states per step, got S={num_samples}. "
                "Call resample_from_iv(..., num_samples=2) (or more), or use double_sample=False."
            )
        resampled = torch.where(
            valid[..., None, None], resampled, torch.zeros((), dtype=resampled.dtype, device=resampled.device)
        )

        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            pred = call_network(self.actor_network, resampled, self._actor_out_key)
        expected = (*action.shape[:-1], num_samples, action.shape[-1])
        if pred.shape != expected:
            raise ValueError(
                f"The actor output has shape {tuple(pred.shape)} on resampled states of shape "
                f"{tuple(resampled.shape)}; expected {expected} (one action per resampled state)."
            )
        residual = pred - action.unsqueeze(-2)  # [*B, S, da]
        weight = valid.to(residual.dtype)[..., None, None]
        n_valid = valid.sum() * action.shape[-1]
        mse = (residual.pow(2) * weight).sum() / (n_valid * num_samples)
        if self.double_sample:
            half = num_samples // 2
            r1 = residual[..., :half, :].mean(-2)
            r2 = residual[..., half:, :].mean(-2)
            loss = (r1 * r2 * weight[..., 0, :]).sum() / n_valid
        else:
            loss = mse
        if not bool(torch.isfinite(loss)):
            raise_non_finite({"action": action, "resampled_observation": resampled.flatten(-2)}, valid)
        out = TensorDict(loss_actor=loss, resampled_mse=mse.detach())
        self._clear_weakrefs(tensordict, out, "actor_network_params")
        return out
