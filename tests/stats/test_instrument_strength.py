"""``instrument_strength``: it recovers known canonical correlations, and its Cragg–Donald statistic has its level."""
from __future__ import annotations

import pytest
import torch
from scipy import stats

from c2l_rl import instrument_strength


def design(n, pis, *, q_extra=0, seed=0):
    """``x_j = pi_j z_j + v_j`` with independent standard normals: ``rho_j = |pi_j| / sqrt(pi_j^2 + 1)``."""
    g = torch.Generator().manual_seed(seed)
    pis = torch.tensor(pis, dtype=torch.float64)
    z = torch.randn(n, len(pis) + q_extra, generator=g, dtype=torch.float64)
    x = z[:, : len(pis)] * pis + torch.randn(n, len(pis), generator=g, dtype=torch.float64)
    return x, z


def test_recovers_the_canonical_correlations_under_a_rotation_and_a_constant_column():
    # 26 regressors, 34 instruments, 40 000 rows: HalfCheetahBullet's state and (state, action) instrument sizes.
    pis = torch.linspace(0.1, 4.0, 26).tolist()
    x, z = design(40_000, pis, q_extra=8)
    rotation, _ = torch.linalg.qr(torch.randn(26, 26, generator=torch.Generator().manual_seed(1), dtype=torch.float64))
    x = torch.cat([x @ rotation + 5.0, torch.full((len(x), 1), 2.0, dtype=torch.float64)], 1)  # invariant to both
    strength = instrument_strength(x, z)
    truth = torch.tensor(sorted((p / (p**2 + 1) ** 0.5 for p in pis), reverse=True), dtype=torch.float64)
    assert (strength.num_regressors, strength.num_instruments, strength.num_rows) == (26, 34, 40_000)
    assert torch.allclose(strength.canonical_correlations, truth, atol=0.02)
    expected_cd = (40_000 - 35) / 34 * 0.1**2  # rho^2 / (1 - rho^2) = pi^2 for the weakest direction
    assert strength.cragg_donald == pytest.approx(expected_cd, rel=0.35)


def test_cragg_donald_is_f_distributed_for_an_irrelevant_instrument():
    # One regressor: CD is the first-stage F(q, n - q - 1), so it exceeds F's 95% quantile 5% of the time.
    n, q, reps = 400, 5, 600
    critical = stats.f.ppf(0.95, q, n - q - 1)
    rejections = sum(instrument_strength(*design(n, [0.0], q_extra=q - 1, seed=s)).cragg_donald > critical
                     for s in range(reps))
    assert stats.binomtest(rejections, reps, 0.05).pvalue > 1e-3, rejections / reps


def test_a_strong_instrument_clears_the_rule_of_thumb_and_a_weak_one_does_not():
    strong = instrument_strength(*design(2000, [1.0, 0.5]))
    weak = instrument_strength(*design(2000, [1.0, 0.02]))
    assert strong.cragg_donald > 100 > 10 > weak.cragg_donald
    assert weak.weakest < 0.1 < strong.weakest and strong.median > strong.weakest


def test_fewer_instruments_than_regressors_is_underidentified():
    x, z = design(500, [1.0, 1.0])
    strength = instrument_strength(x, z[:, :1])
    assert strength.weakest == 0.0 and strength.cragg_donald == 0.0


@pytest.mark.parametrize("x, z, message", [
    (torch.randn(10, 2), torch.randn(9, 2), "same rows"),
    (torch.ones(10, 2), torch.randn(10, 2), "x does not vary"),
    (torch.randn(10, 2), torch.zeros(10, 3), "z does not vary"),
    (torch.randn(4, 2), torch.randn(4, 3), "more rows than instruments"),
    (torch.randn(10, 2), torch.full((10, 2), float("nan")), "NaN"),
])
def test_validates_its_input(x, z, message):
    with pytest.raises(ValueError, match=message):
        instrument_strength(x, z)
