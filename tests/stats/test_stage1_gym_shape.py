"""Stage I at gym shapes: a nonlinear MLP expert with state dim 20-28 and action dim 6-8 (tests/stats/systems.py).

What is asserted: the level at valid lags (duration 1 and the valid lags of d = 3), power at invalid
lags and the exact lag, that the placebo check flags a misspecified test, that the moment test runs at
HalfCheetah / Ant dimensions, and that cross-fitting leaks nothing (a trajectory's residual does not depend on its own actions).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from c2l_rl.episodes import episode_folds, episode_table
from c2l_rl.stats.ab_criterion import find_valid_iv
from c2l_rl.stats.nonlinear_iv import CrossFittedIV

from tests.stats.systems import mlp_tcn

torch.set_num_threads(1)


@pytest.mark.slow
def test_level_at_valid_lags_of_a_nonlinear_expert():
    """Duration 1 (every lag valid) and lags 2, 3 of d = 3: p-values of valid lags at alpha = 0.05.

    25 valid-lag tests: 1.25 rejections expected at the nominal level; 5 or more has probability 0.01.
    The misspecification of l (a random MLP expert, estimated from 12 trajectories) is large here:
    the test must not see it.
    """
    p_valid = []
    for i in range(5):
        d1 = mlp_tcn(12, 600, 1, seed=600 + i, scale=0.6)
        p_valid += find_valid_iv(d1, max_lag=3, alpha=0.05, seed=i).p_values
        d3 = mlp_tcn(12, 600, 3, seed=700 + i, scale=0.6)
        p_valid += find_valid_iv(d3, max_lag=3, alpha=0.05, seed=i).p_values[1:]
    p_valid = np.array(p_valid)
    assert p_valid.size == 25
    assert np.mean(p_valid <= 0.05) <= 4 / 25, np.round(p_valid, 3)
    assert np.sum(p_valid <= 0.01) <= 1, np.round(p_valid, 3)  # 0.25 expected at the nominal level


@pytest.mark.slow
def test_power_at_invalid_lags_finds_d_minus_1():
    data = mlp_tcn(20, 600, 4, "laplace", seed=800, scale=0.6)
    result = find_valid_iv(data, max_lag=5, seed=0)
    assert result.lag == 3, result.table()
    assert result.tests[0].p_value < 1e-8 and result.tests[1].p_value < result.alpha


@pytest.mark.parametrize("duration", [1, 2])
def test_placebo_check_flags_a_misspecified_test_and_passes_the_default(duration):
    """The placebo lags 4, 5 are valid here. A linear ``l`` of the MLP expert leaves an error that the slow
    positions carry past ``max_lag``: its test rejects every lag, and the check says so. The default passes."""
    data = mlp_tcn(12, 600, duration, seed=610, scale=0.6)
    with pytest.warns(UserWarning, match=r"rejects the placebo lags 4, 5 .* not calibrated on these data: a linear l"):
        linear = find_valid_iv(data, max_lag=3, regression="linear", seed=0)
    assert linear.calibrated is False and linear.placebo_p_value <= linear.alpha, linear.table()
    assert "REJECTS: the p-values are not calibrated" in linear.table()
    default = find_valid_iv(data, max_lag=3, seed=0)
    assert [t.lag for t in default.placebo] == [4, 5]
    assert default.calibrated is True and default.placebo_p_value > 0.01, default.table()


@pytest.mark.parametrize("state_dim, action_dim", [(26, 6), (28, 8)])
def test_the_moment_test_runs_at_halfcheetah_and_ant_dimensions(state_dim, action_dim):
    data = mlp_tcn(10, 400, 2, seed=900, state_dim=state_dim, action_dim=action_dim, scale=0.6)
    result = find_valid_iv(data, max_lag=3, seed=0)
    for t in result.tests:
        moment = t.outcome("moment")
        assert moment.ran and moment.df >= 16, result.table()
        assert moment.used and "null directions" in moment.note
    table = result.table()
    assert "moment stat" in table and "df" in table


@pytest.mark.parametrize("features", ["kernel", "mlp"])
def test_cross_fitting_leaks_nothing(features):
    """Perturbing one trajectory's actions changes its residual by exactly the perturbation (its l never
    saw it), while the trajectories of the other fold, whose l was fitted on it, do change."""
    data = mlp_tcn(6, 200, 2, seed=901, state_dim=8, action_dim=2)
    table = episode_table(data)
    folds = episode_folds(table.num_episodes, 2, seed=0)
    rows = table.lagged_rows(1, history=1)
    instruments = torch.cat([table.observation[rows - 1], table.action[rows - 2]], 1)
    kwargs = dict(features=features, seed=0, hidden_sizes=(16,), min_steps=50, epochs=1)
    base = CrossFittedIV(**kwargs).prepare(table, folds).residuals(rows, instruments)
    victim = 0
    delta = torch.zeros_like(table.action)
    delta[table.episode == victim] = torch.randn(int((table.episode == victim).sum()), 2, dtype=torch.float64,
                                                 generator=torch.Generator().manual_seed(0))
    perturbed_table = type(table)(table.observation, table.action + delta, table.episode, table.step,
                                  table.source_index, table.episode_lengths)
    # the instrument keeps the original past actions: only the regression target a_t changes
    after = CrossFittedIV(**kwargs).prepare(perturbed_table, folds).residuals(rows, instruments)
    own = table.episode[rows] == victim
    assert torch.allclose(after[own] - base[own], delta[rows][own], atol=1e-8)
    other_fold = folds[table.episode[rows]] != folds[victim]
    assert (after[other_fold] - base[other_fold]).abs().max() > 1e-4


def test_crossfitted_iv_validation():
    with pytest.raises(ValueError, match="features must be one of"):
        CrossFittedIV(features="tree")
    with pytest.raises(ValueError, match="ridge"):
        CrossFittedIV(ridge=-1.0)
    with pytest.raises(RuntimeError, match="not prepared"):
        CrossFittedIV().residuals(torch.arange(3), torch.zeros(3, 2))
