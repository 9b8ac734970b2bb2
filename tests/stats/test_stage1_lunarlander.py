"""Stage I on real demonstrations: LunarLanderContinuous with the shipped SAC expert (3-TCN)."""
from __future__ import annotations

import warnings

import pytest

from c2l_rl import collect_demonstrations, find_valid_iv, load_expert


@pytest.fixture(scope="module")
def lunar_d3():
    return collect_demonstrations(
        "LunarLanderContinuous", load_expert("LunarLanderContinuous"), 20, max_steps=300, seed=1,
        confounding=dict(duration=3, distribution="normal", scale=0.1),
    )


def test_pooled_test_rejects_every_lag_of_the_mlp_expert(lunar_d3):
    """On all 20 x 300 pairs the sieve's approximation error of the MLP expert is detected at every lag."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = find_valid_iv(lunar_d3, max_lag=4, regression="nonlinear", seed=0)
    assert result.lag is None
    assert max(result.p_values) < 1e-10


def test_the_per_trajectory_vote_finds_d_minus_1(lunar_d3):
    result = find_valid_iv(lunar_d3, max_lag=4, aggregate="episodes", seed=0)
    assert result.lag == 2, result
    rates = result.rejection_rates
    assert rates[0] > 0.6  # the invalid lag 1: most trajectories reject it
    assert max(rates[1:]) <= 0.25  # the valid lags: misspecification rejects a few
