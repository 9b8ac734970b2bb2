"""The incremental moment test (c2l_rl/stats/incremental_test.py): level with l estimated, power, validation."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from c2l_rl.stats.incremental_test import incremental_moment_test


def _ma_system(seed: int, invalid: bool, n: int = 6000):
    """x depends on e_t, e_{t-1}, e_{t-2}; y = x B + u_t + u_{t-1} (+ noise); z_k = (e, u) at t-1, z_{k+1} at t-2.
    The instrument under test carries u_{t-1} only when ``invalid``; every series is serially dependent."""
    g = torch.Generator().manual_seed(seed)
    e = torch.randn(n + 2, 2, dtype=torch.float64, generator=g)
    u = torch.randn(n + 2, 1, dtype=torch.float64, generator=g)
    x = e[2:] + 0.8 * e[1:-1] + 0.6 * e[:-2] + u[2:] + u[1:-1]
    y = x @ torch.tensor([[1.0, -1.0], [0.5, 2.0]], dtype=torch.float64) + u[2:] + u[1:-1]
    y = y + 0.5 * torch.randn(n, 2, dtype=torch.float64, generator=g)
    shown = u[1:-1] if invalid else torch.randn(n, 1, dtype=torch.float64, generator=g)
    z_k = torch.cat([e[1:-1], shown], 1)
    z_next = torch.cat([e[:-2], torch.randn(n, 1, dtype=torch.float64, generator=g)], 1)
    return x, y, z_k, z_next, torch.arange(n).reshape(-1, 50)


def test_level_with_an_estimated_l_and_power():
    p_null = np.array([incremental_moment_test(*_ma_system(s, False)).p_value for s in range(40)])
    assert np.mean(p_null <= 0.05) <= 0.125, np.round(p_null, 3)  # 2 expected; 5 or more: P ~ 0.05
    assert np.mean(p_null <= 0.2) >= 0.05  # not degenerate (an uncorrected test would be far off the other way)
    p_alt = [incremental_moment_test(*_ma_system(100 + s, True)).p_value for s in range(5)]
    assert max(p_alt) < 1e-6, p_alt


def test_every_direction_and_action_dimension_is_tested():
    """df = every direction of z_k (3) times every action dimension (2); nothing is absorbed by the fit."""
    x, y, z_k, z_next, members = _ma_system(0, False)
    result = incremental_moment_test(x, y, z_k, z_next, members)
    assert result.ran and result.df == 3 * 2 and result.num_blocks == 120 and result.note == ""


def test_block_budget_and_validation():
    x, y, z_k, z_next, members = _ma_system(1, False, n=1000)
    few = incremental_moment_test(x, y, z_k, z_next, members[:12])  # 12 blocks: 1 moment at most
    assert few.ran and few.df == 1 and "of 3 instrument directions" in few.note
    none = incremental_moment_test(x, y, z_k, z_next, members[:5])
    assert not none.ran and "too few" in none.note
    with pytest.raises(ValueError, match="under-identified"):
        incremental_moment_test(x, y, z_k, z_next[:, :1], members)
    with pytest.raises(ValueError, match="rows"):
        incremental_moment_test(x[:10], y, z_k, z_next, members)
    bad = y.clone()
    bad[3, 0] = math.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        incremental_moment_test(x, bad, z_k, z_next, members)
