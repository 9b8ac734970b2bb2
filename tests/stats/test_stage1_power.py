"""Stage I's default on random Linear systems (a new A, B and LQR gain per dataset): level, power, the class of l.

The systems are drawn like ``make_env("Linear", system_seed=...)`` (tests/stats/systems.py); the seeds
here (4000-4999) were not used to design or calibrate anything.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import c2l_rl.stats.ab_criterion as ab
from c2l_rl.stats.ab_criterion import find_valid_iv

from tests.stats.systems import linear_tcn, mlp_tcn

torch.set_num_threads(1)

DISTRIBUTIONS = ("uniform", "laplace", "exponential", "student_t", "beta")


def _system(duration: int, i: int, *, n: int = 20, steps: int = 250):
    seed = 4000 + 100 * duration + i
    return linear_tcn(n, steps, duration, DISTRIBUTIONS[i % 5], seed=seed, system_seed=seed)


def test_level_at_valid_lags_on_random_linear_systems():
    """Duration 1 (every lag valid), 6 systems x 8 lags, and the valid lags 2..8 of 3 systems with d = 3, at
    alpha = 0.05: 69 valid-lag tests, 3.5 rejections expected at the nominal level (lags of one dataset are
    dependent, so the bound is loose: 10 or more would be a size above ~0.15)."""
    p_valid = []
    for i in range(6):
        p_valid += find_valid_iv(_system(1, i), max_lag=8, alpha=0.05, seed=0).p_values
    for i in range(3):
        result = find_valid_iv(_system(3, i), max_lag=8, alpha=0.05, seed=0)
        assert result.regression == "linear", result.table()
        p_valid += result.p_values[1:]
    p_valid = np.array(p_valid)
    assert p_valid.size == 69
    assert np.sum(p_valid <= 0.05) <= 9, np.round(p_valid, 3)
    assert np.sum(p_valid <= 0.01) <= 3, np.round(p_valid, 3)


@pytest.mark.parametrize("duration", [4, 5])
def test_exact_lag_at_d_4_and_5_on_random_linear_systems(duration):
    """The former default (kernel l, null directions only) found the exact lag here in 2 of 6 calibration
    systems at d = 4 and 5; the default must find it in at least 3 of 4 fresh ones, and the incremental
    test (every direction of z_{d-2}) must reject the last invalid lag strongly in most."""
    exact, incremental_p = 0, []
    for i in range(4):
        result = find_valid_iv(_system(duration, i), max_lag=8, seed=0)
        exact += result.lag == duration - 1
        last_invalid = result.tests[duration - 3]
        incremental_p.append(last_invalid.outcome("moment").p_value if result.regression == "linear" else math.nan)
    assert exact >= 3, (exact, incremental_p)
    assert sum(not math.isnan(p) for p in incremental_p) >= 3, incremental_p  # auto chose linear
    assert np.nanmedian(incremental_p) < 1e-10, incremental_p


def test_incremental_test_has_more_power_than_the_overidentification_test():
    """At the last invalid lag (d - 2) of d = 6 with 10 trajectories, testing every direction of z with l fitted
    on z_{k+1} rejects far more strongly than the over-identification test of the in-sample 2SLS."""
    ratios = []
    for i in range(3):
        result = find_valid_iv(_system(6, i, n=10), max_lag=6, regression="linear", seed=0)
        last_invalid = result.tests[3]
        inc, overid = last_invalid.outcome("moment"), last_invalid.outcome("overid")
        assert inc.used and not overid.used and inc.df > overid.df, result.table()
        ratios.append(math.log10(max(inc.p_value, 1e-300)) - math.log10(max(overid.p_value, 1e-300)))
    assert sum(r < 0 for r in ratios) >= 2 and np.median(ratios) < -1, ratios


def test_the_linear_moment_option_keeps_the_former_test():
    data = _system(3, 0)
    before = ab.LINEAR_MOMENT
    try:
        ab.LINEAR_MOMENT = "overid"
        old = find_valid_iv(data, max_lag=3, regression="linear", seed=0)
    finally:
        ab.LINEAR_MOMENT = before
    new = find_valid_iv(data, max_lag=3, regression="linear", seed=0)
    assert [o.name for o in old.tests[0].tests] == ["moment", "hsic"]
    assert [o.name for o in new.tests[0].tests] == ["moment", "overid", "hsic"]
    assert [t.outcome("overid").p_value for t in new.tests] == [t.moment_p_value for t in old.tests]


def test_auto_chooses_linear_on_a_linear_system_and_kernel_on_a_nonlinear_one():
    linear = find_valid_iv(_system(3, 1), max_lag=4, seed=0)
    sel = linear.selection
    assert linear.regression == "linear" and sel.candidate == "linear" and sel.fallback == "", linear.table()
    assert sel.lag == 4 and sel.loss("linear") <= min(v for _, v in sel.losses) + 2 * dict(sel.standard_errors)["linear"]
    # a gym-shaped nonlinear system (random MLP expert, 8-dim state): the criterion itself prefers a kernel l
    for seed in (3000, 3001):
        nonlinear = find_valid_iv(mlp_tcn(20, 500, 2, seed=seed, scale=0.6, state_dim=8, action_dim=2),
                                  max_lag=4, seed=0)
        sel = nonlinear.selection
        assert nonlinear.regression == "kernel" and sel.candidate.startswith("kernel(") and sel.fallback == "", \
            nonlinear.table()
        assert nonlinear.test == "moment" and nonlinear.lag == 1, nonlinear.table()
        assert sel.loss("linear") > sel.loss(sel.candidate) + 2 * dict(sel.standard_errors)["linear"]
        assert "regression='auto' chose kernel" in nonlinear.table()


def test_auto_falls_back_to_the_kernel_l_when_the_linear_l_rejects_every_lag():
    """A gym-shaped MLP expert (20-dim state, 6-dim action) where the criterion cannot resolve the misfit at
    lag 6: the linear l rejects every lag, so the kernel l decides (and says so)."""
    data = mlp_tcn(20, 600, 2, "laplace", seed=2100, scale=0.6)
    result = find_valid_iv(data, max_lag=6, seed=0)
    sel = result.selection
    assert sel.candidate == "linear" and result.regression == "kernel", result.table()
    assert "linear l failed (every lag 1..6 was rejected)" in sel.fallback
    assert result.lag == 1 and "kernel l used instead" in result.table()
    assert result.tests[0].outcome("moment").used and "null directions" in result.tests[0].outcome("moment").note
