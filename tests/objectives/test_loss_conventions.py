"""torchrl's LossModule conventions on all three Stage II losses: ``loss_mask_key`` and ``reduction``.

torchrl's ``loss_mask_key`` is ``"auto"`` by default (the padding masks present), a key (that entry only)
or ``None`` (no padding mask). Each case must change which steps count, and each must equal the loss
computed on exactly those steps with no mask at all.
"""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from c2l_rl import DMLIVLoss, MinimaxIVLoss, ResamplingIVLoss
from c2l_rl.training.dml import fit_fold_nuisances

N = 120
DS, DA, S = 2, 1, 4


def _masks(g):
    iv_mask = torch.ones(N, dtype=torch.bool)
    iv_mask[:7] = False
    padding = torch.rand(N, generator=g) > 0.3
    other = torch.rand(N, generator=g) > 0.5
    return iv_mask, padding, other


@pytest.fixture(scope="module")
def nuisances():
    g = torch.Generator().manual_seed(1)
    z = torch.randn(N, DS, generator=g)
    h = z + 0.1 * torch.randn(N, DS, generator=g)
    a = h.sum(-1, keepdim=True)
    fold = torch.arange(N) % 2
    return fit_fold_nuisances(z, h, a, fold, lag=1, history=1, folds=2, steps=10, seed=0)


def _batch(seed=0):
    g = torch.Generator().manual_seed(seed)
    iv_mask, padding, other = _masks(g)
    obs = torch.randn(N, DS, generator=g)
    return TensorDict(
        {
            "observation": obs,
            "action": torch.randn(N, DA, generator=g),
            "iv_observation": torch.randn(N, DS, generator=g),
            "resampled_observation": torch.randn(N, S, DS, generator=g),
            "dml_fold": torch.arange(N) % 2,
            "iv_mask": iv_mask,
            ("collector", "mask"): padding,
            ("meta", "real"): other,
        },
        batch_size=[N],
    )


LOSSES = ("resampling", "minimax", "dml")


def _make(kind, nuisances, **kwargs):
    torch.manual_seed(0)
    actor = nn.Linear(DS, DA)
    if kind == "resampling":
        return ResamplingIVLoss(actor, **kwargs)
    if kind == "minimax":
        return MinimaxIVLoss(actor, nn.Linear(DS, DA), discriminator_penalty=0.0, **kwargs)
    return DMLIVLoss(actor, nuisances, num_samples=4, seed=0, **kwargs)


def _on_rows(kind, nuisances, data, rows):
    """The loss of a fresh copy on exactly ``rows``, with every mask True."""
    subset = data[rows].clone()
    for key in ("iv_mask", ("collector", "mask"), ("meta", "real")):
        subset[key] = torch.ones(subset.shape, dtype=torch.bool)
    return _make(kind, nuisances)(subset)["loss_actor"]


@pytest.mark.parametrize("kind", LOSSES)
def test_loss_mask_key_auto_none_and_a_key_select_the_steps(kind, nuisances):
    data = _batch()
    iv, padding, other = data["iv_mask"], data["collector", "mask"], data["meta", "real"]
    loss = _make(kind, nuisances)
    assert loss.loss_mask_key == "auto"
    cases = {"auto": iv & padding, None: iv, ("meta", "real"): iv & other}
    values = {}
    for mask_key, rows in cases.items():
        loss = _make(kind, nuisances)
        loss.loss_mask_key = mask_key
        values[mask_key] = loss(data)["loss_actor"]
        torch.testing.assert_close(values[mask_key], _on_rows(kind, nuisances, data, rows))
    assert len({round(float(v.detach()), 6) for v in values.values()}) == 3, values


@pytest.mark.parametrize("kind", LOSSES)
def test_a_named_loss_mask_that_is_missing_is_an_error(kind, nuisances):
    loss = _make(kind, nuisances)
    loss.loss_mask_key = "not_there"
    with pytest.raises(KeyError, match="loss_mask_key names 'not_there'"):
        loss(_batch())


@pytest.mark.parametrize("kind", LOSSES)
def test_auto_mask_adds_the_set_keys_mask_to_torchrls_own(kind, nuisances):
    data = _batch()
    loss = _make(kind, nuisances)
    loss.set_keys(mask=("meta", "real"))
    expected = _on_rows(kind, nuisances, data, data["iv_mask"] & data["meta", "real"] & data["collector", "mask"])
    torch.testing.assert_close(loss(data)["loss_actor"], expected)


def test_dml_loss_reductions_agree_with_mean(nuisances):
    data = _batch()
    valid = data["iv_mask"] & data["collector", "mask"]
    mean = _make("dml", nuisances)(data)["loss_actor"]
    total = _make("dml", nuisances, reduction="sum")(data)["loss_actor"]
    per_step = _make("dml", nuisances, reduction="none")(data)["loss_actor"]
    assert per_step.shape == (N, DA)
    assert bool((per_step[~valid] == 0).all())
    torch.testing.assert_close(total, per_step.sum())
    torch.testing.assert_close(mean, total / (valid.sum() * DA))
    with pytest.raises(ValueError, match="reduction must be one of"):
        _make("dml", nuisances, reduction="max")
