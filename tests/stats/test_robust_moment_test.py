"""The continuously-updated J test (c2l_rl/stats/robust_moment_test.py) and Stage I's switch to it for weak
maintained instruments."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from c2l_rl.stats.ab_criterion import find_valid_iv
from c2l_rl.stats.robust_moment_test import cue_j_test

from tests.stats.systems import linear_tcn

torch.set_num_threads(1)


def _weak(seed: int, n: int = 4000, strength: float = 0.03):
    """x = strength * z + confounder; y = x B + confounder: 2SLS on z is pulled towards OLS."""
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(n, 5, dtype=torch.float64, generator=g)
    u = torch.randn(n, 1, dtype=torch.float64, generator=g)
    x = strength * z[:, :3] + u + 0.5 * torch.randn(n, 3, dtype=torch.float64, generator=g)
    y = x @ torch.tensor([[1.0], [-1.0], [0.5]], dtype=torch.float64) + 2.0 * u
    return x, y, z, torch.arange(n).reshape(-1, 50)


def test_level_under_weak_instruments():
    """2SLS on these instruments is pulled towards OLS (the confounded fit); the J statistic minimised over B with
    its covariance re-evaluated at each B keeps the level: 30 datasets at 0.05, 1.5 rejections expected."""
    robust = np.array([cue_j_test(*_weak(seed)).p_value for seed in range(30)])
    assert np.mean(robust <= 0.05) <= 0.1, np.round(robust, 3)
    assert np.mean(robust <= 0.5) >= 0.2, np.round(robust, 3)  # not degenerate


def test_power_and_result_fields():
    x, y, z, members = _weak(0, strength=0.5)
    valid = cue_j_test(x, y, z, members)
    invalid = cue_j_test(x, y + 0.3 * z[:, 4:], z, members)
    assert valid.ran and valid.df == 2 and valid.num_blocks == 80 and valid.p_value > 0.01
    assert invalid.p_value < 1e-8 and invalid.statistic > valid.statistic


def test_validation():
    x, y, z, members = _weak(1, n=600)
    with pytest.raises(ValueError, match="more instrument columns"):
        cue_j_test(x, y, z[:, :3], members)
    with pytest.raises(ValueError, match="rows"):
        cue_j_test(x[:5], y, z, members)
    bad = z.clone()
    bad[0, 0] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        cue_j_test(x, y, bad, members)
    few = cue_j_test(x, y, z, members[:8])
    assert not few.ran and "blocks" in few.note


def test_stage1_switches_to_the_robust_test_on_weak_long_lags_and_keeps_the_level():
    """Fast closed loops (LQR action cost 1): the maintained instruments of the long lags are weak. Valid lags of
    4 duration-1 systems at alpha = 0.05: 32 tests, 1.6 rejections expected."""
    p_valid, switched = [], 0
    for i in range(4):
        seed = 4500 + i
        data = linear_tcn(20, 250, 1, ("laplace", "uniform", "exponential", "beta")[i], seed=seed, system_seed=seed,
                          action_cost=1.0)
        result = find_valid_iv(data, max_lag=8, alpha=0.05, seed=0)
        assert result.regression == "linear", result.table()
        p_valid += result.p_values
        switched += sum("continuously-updated J" in t.outcome("moment").note for t in result.tests)
    assert switched >= 16, switched
    assert np.sum(np.array(p_valid) <= 0.05) <= 5, np.round(p_valid, 3)


def test_the_switch_keeps_the_exact_lag_where_the_plug_in_test_rejected_the_valid_lag():
    """A fast-closed-loop system with d = 6 (system 4768, found by searching 4750-4771 for a case where the two
    disagree): the incremental test's 2SLS on the weak z_6 rejects the valid lag 5 (p = 1e-6) and the search
    answers 6; with the switch the robust test accepts it (p = 0.74) and the search answers 5."""
    import c2l_rl.stats.ab_criterion as ab

    data = linear_tcn(20, 250, 6, "exponential", seed=4768, system_seed=4768, action_cost=1.0)
    before = ab.WEAK_INSTRUMENT_CD
    try:
        ab.WEAK_INSTRUMENT_CD = None
        plug_in = find_valid_iv(data, max_lag=8, seed=0, regression="linear")
    finally:
        ab.WEAK_INSTRUMENT_CD = before
    robust = find_valid_iv(data, max_lag=8, seed=0, regression="linear")
    assert plug_in.lag == 6 and robust.lag == 5, robust.table()
    assert "continuously-updated J" in robust.tests[4].outcome("moment").note
    assert plug_in.tests[4].outcome("moment").p_value < 1e-4 < robust.tests[4].outcome("moment").p_value
