"""annotate_instrument and the networks reading it."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from c2l_rl.stats.instrument_strength import instrument_strength
from c2l_rl.training.instruments import annotate_instrument, instrument_keys, lag_strength
from c2l_rl.training.networks import make_discriminator


def _data():
    obs = torch.arange(12.0).reshape(2, 6, 1)
    data = TensorDict({"observation": obs, "action": 100 + obs,
                       ("collector", "mask"): torch.ones(2, 6, dtype=torch.bool),
                       ("next", "done"): torch.zeros(2, 6, 1, dtype=torch.bool)}, [2, 6])
    data["collector", "mask"][1, 5] = False  # padding
    data["next", "done"][0, 2] = True  # a second episode starts at row 0, t = 3
    return data


def test_state_action_instrument_is_the_action_before_the_lagged_state_of_the_same_episode():
    out = annotate_instrument(_data(), 1, instrument="state_action")
    # row 0: episodes [0, 1, 2] and [3, 4, 5]; t >= k + 1 = 2 within each
    assert out["iv_mask"].tolist() == [[False, False, True, False, False, True],
                                       [False, False, True, True, True, False]]
    assert out["iv_observation"][0, 2, 0] == 1.0 and out["iv_action"][0, 2, 0] == 100.0  # s_1, a_0
    assert out["iv_observation"][0, 5, 0] == 4.0 and out["iv_action"][0, 5, 0] == 103.0  # s_4, a_3
    assert out["iv_action"][1, 4, 0] == 108.0  # a_{4-1-1} of row 1
    assert (out["iv_action"][~out["iv_mask"]] == 0).all()
    state = annotate_instrument(_data(), 1)
    assert "iv_action" not in state.keys() and state["iv_mask"].sum() > out["iv_mask"].sum()


def test_validation_and_discriminator_inputs():
    with pytest.raises(ValueError, match="instrument must be one of"):
        annotate_instrument(_data(), 1, instrument="history")
    with pytest.raises(ValueError, match="actions"):
        annotate_instrument(_data().exclude("action"), 1, instrument="state_action")
    assert instrument_keys("state") == ["iv_observation"]
    f = make_discriminator(1, 1, {"hidden_sizes": [8]}, instrument="state_action")
    out = f(annotate_instrument(_data(), 1, instrument="state_action"))
    assert out["iv_critic"].shape == (2, 6, 1) and (out["iv_critic"] == 0).all()  # zero-initialised output layer
    assert any(p.abs().sum() > 0 for p in f.parameters())  # but not a dead network: hidden layers are random


def test_lag_strength_uses_the_usable_steps_only():
    g = torch.Generator().manual_seed(0)
    states, actions = torch.randn(3, 50, 2, generator=g), torch.randn(3, 50, 1, generator=g)
    mask = torch.ones(3, 50, dtype=torch.bool)
    mask[2, 30:] = False
    states[2, 30:] = 1e6  # padding: it would dominate every correlation if it were used
    data = TensorDict({"observation": states, "action": actions, ("collector", "mask"): mask}, batch_size=[3, 50])
    strength = lag_strength(data, 2, instrument="state_action")
    x = torch.cat([states[i, 3:length] for i, length in enumerate((50, 50, 30))])
    z = torch.cat([torch.cat([states[i, 1:length - 2], actions[i, :length - 3]], -1)
                   for i, length in enumerate((50, 50, 30))])
    expected = instrument_strength(x, z)
    assert strength.num_rows == 47 + 47 + 27 and strength.num_instruments == 3
    assert torch.allclose(strength.canonical_correlations, expected.canonical_correlations)
    assert torch.equal(data["observation"], states)  # not modified


def test_lag_strength_validates_its_input():
    with pytest.raises(ValueError, match="TensorDict of demonstrations"):
        lag_strength(torch.zeros(3, 5), 1)
    with pytest.raises(ValueError, match="no states under 'obs'"):
        lag_strength(_data(), 1, observation_key="obs")
    with pytest.raises(ValueError, match="lag"):
        lag_strength(_data(), 0)
