"""The instrument of Stage II: ``s_{t-k}`` (``"state"``) or Stage I's ``(s_{t-k}, a_{t-k-1})`` (``"state_action"``).

:class:`~c2l_rl.IVFinder` writes ``iv_observation = s_{t-k}`` and ``iv_mask``. The state-action
instrument, Stage I's default candidate, adds ``iv_action = a_{t-k-1}`` of the same episode
(valid under the k-TCN model whenever ``s_{t-k}`` is: both depend on confounders up to
``u_{t-k-1}`` only) and needs ``t >= k + 1``, so it narrows ``iv_mask``.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from c2l_rl.training.instruments import annotate_instrument
    >>> data = TensorDict(observation=torch.arange(5.).reshape(1, 5, 1),
    ...                   action=10 + torch.arange(5.).reshape(1, 5, 1), batch_size=[1, 5])
    >>> out = annotate_instrument(data, 1, instrument="state_action")
    >>> out["iv_observation"][0, :, 0].tolist(), out["iv_action"][0, :, 0].tolist(), out["iv_mask"][0].tolist()
    ([0.0, 0.0, 1.0, 2.0, 3.0], [0.0, 0.0, 10.0, 11.0, 12.0], [False, False, True, True, True])
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from c2l_rl.episodes import segment_episodes
from c2l_rl.stats.instrument_strength import InstrumentStrength, instrument_strength
from c2l_rl.transforms.iv import IVFinder
from c2l_rl.validation import check_int

__all__ = ["INSTRUMENTS", "annotate_instrument", "instrument_keys", "lag_strength"]

#: The Stage II instruments.
INSTRUMENTS = ("state", "state_action")


def instrument_keys(instrument: str) -> list[NestedKey]:
    """The entries the adversary reads for an instrument."""
    if instrument not in INSTRUMENTS:
        raise ValueError(f"instrument must be one of {INSTRUMENTS}, got {instrument!r}.")
    return ["iv_observation"] if instrument == "state" else ["iv_observation", "iv_action"]


def annotate_instrument(
    data: TensorDictBase,
    lag: int,
    *,
    instrument: str = "state",
    action_key: NestedKey = "action",
    iv_action_key: NestedKey = "iv_action",
) -> TensorDictBase:
    """Annotates ``[N, T]`` (or flat, see :class:`~c2l_rl.IVFinder`) data with the instrument, in place.

    Args:
        data: demonstrations.
        lag: the instrument lag ``k >= 1``.

    Keyword Args:
        instrument: ``"state"`` (``iv_observation``) or ``"state_action"`` (also ``iv_action`` =
            ``a_{t-k-1}``, and ``iv_mask`` False where ``t < k + 1``).
        action_key: the demonstrated action.
        iv_action_key: where to write ``a_{t-k-1}``.

    Returns:
        ``data``.
    """
    lag = check_int("lag", lag, minimum=1)
    instrument_keys(instrument)
    data = IVFinder(lag=lag)(data)
    if instrument == "state":
        return data
    action = data.get(action_key, default=None)
    if action is None:
        raise ValueError(f"The state-action instrument needs the actions under {action_key!r}; the data has none.")
    seg = segment_episodes(data)
    total = data.batch_size.numel()
    flat_action = action.reshape(total, action.shape[-1])
    rows = torch.nonzero(seg.step >= lag + 1).flatten()
    src, lagged = seg.order[rows], seg.order[rows - lag - 1]
    iv_action = torch.zeros_like(flat_action)
    iv_action[src] = flat_action[lagged]
    keep = torch.zeros(total, dtype=torch.bool, device=action.device)
    keep[src] = True
    data.set(iv_action_key, iv_action.reshape(action.shape))
    data.set("iv_mask", data.get("iv_mask") & keep.reshape(data.batch_size))
    return data


def lag_strength(data: TensorDictBase, lag: int, *, instrument: str = "state",
                 observation_key: NestedKey = "observation") -> InstrumentStrength:
    """How strong lag ``k``'s instrument is for the states ``s_t`` of demonstrations ``data``.

    :func:`~c2l_rl.stats.instrument_strength.instrument_strength` of ``s_t`` against ``z = s_{t-k}``
    (``instrument="state"``, what C2L's resampling conditions on) or ``(s_{t-k}, a_{t-k-1})``
    (``"state_action"``), over the steps that have the instrument and are not padding. It reads no action
    label beyond the instrument itself, so it can inform a choice without touching the evaluation.

    Args:
        data: ``[N, T]`` demonstrations (or flat, see :class:`~c2l_rl.IVFinder`); not modified.
        lag: the instrument lag ``k >= 1``.

    Keyword Args:
        instrument: one of :data:`INSTRUMENTS`.
        observation_key: the state ``s_t``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from c2l_rl.training.instruments import lag_strength
        >>> g = torch.Generator().manual_seed(0)
        >>> s = torch.zeros(4, 500, 1)
        >>> for t in range(1, 500):  # s_t = 0.9 s_{t-1} + e_t: corr(s_t, s_{t-k}) = 0.9^k
        ...     s[:, t] = 0.9 * s[:, t - 1] + torch.randn(4, 1, generator=g)
        >>> data = TensorDict(observation=s, action=torch.zeros(4, 500, 1), batch_size=[4, 500])
        >>> round(lag_strength(data, 2).weakest, 1)
        0.8
    """
    if not isinstance(data, TensorDictBase):
        raise ValueError(f"data must be a TensorDict of demonstrations, got {type(data).__name__}.")
    if data.get(observation_key, default=None) is None:
        raise ValueError(f"data has no states under {observation_key!r}; its keys are {sorted(map(str, data.keys()))}.")
    annotated = annotate_instrument(data.clone(), lag, instrument=instrument)
    usable = annotated.get("iv_mask") & annotated.get(("collector", "mask"), torch.ones_like(annotated.get("iv_mask")))
    z = torch.cat([annotated.get(key)[usable] for key in instrument_keys(instrument)], -1)
    return instrument_strength(annotated.get(observation_key)[usable], z)
