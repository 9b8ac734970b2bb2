"""Block nulls for serially dependent pairs: level where the i.i.d. null fails, the F law, HSIC, Bonferroni."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from c2l_rl.episodes import EpisodeTable
from c2l_rl.stats.block_null import block_hsic_test, block_wald_test, bonferroni
from c2l_rl.stats.kernels import KernelFeatureMap

torch.set_num_threads(1)


def _ar_series(n: int, dim: int, rho: float, g: torch.Generator) -> torch.Tensor:
    e = torch.randn(n, dim, dtype=torch.float64, generator=g)
    x = torch.zeros_like(e)
    for t in range(1, n):
        x[t] = rho * x[t - 1] + math.sqrt(1 - rho**2) * e[t]
    return x


@pytest.mark.slow
def test_block_wald_holds_its_level_on_serially_dependent_moments_where_an_iid_wald_does_not():
    g = torch.Generator().manual_seed(0)
    p_block, p_iid = [], []
    members = torch.arange(4000).reshape(-1, 50)  # 80 blocks of 50
    singles = torch.arange(4000).reshape(-1, 1)  # i.i.d. null: every pair its own block
    for _ in range(200):
        h = _ar_series(4000, 2, 0.8, g)  # AR(1) moment summands with mean 0
        p_block.append(block_wald_test(h, members).p_value)
        p_iid.append(block_wald_test(h, singles).p_value)
    p_block, p_iid = np.array(p_block), np.array(p_iid)
    assert np.mean(p_block <= 0.05) <= 0.09  # nominal 0.05 (200 tests: sd 0.015)
    assert np.mean(p_iid <= 0.05) >= 0.3  # the i.i.d. null is far too liberal
    assert np.mean(p_block) > 0.4


def test_block_wald_detects_a_mean_and_reports_df_and_blocks():
    g = torch.Generator().manual_seed(1)
    h = _ar_series(5000, 3, 0.5, g) + torch.tensor([0.0, 0.0, 0.2], dtype=torch.float64)
    result = block_wald_test(h, torch.arange(5000).reshape(-1, 50))
    assert result.ran and result.df == 3 and result.num_blocks == 100 and result.p_value < 1e-6
    degenerate = torch.cat([h, h[:, :1]], 1)  # a duplicated moment adds no degree of freedom
    assert block_wald_test(degenerate, torch.arange(5000).reshape(-1, 50)).df == 3


def test_block_wald_refuses_more_moments_than_blocks_support():
    h = torch.randn(500, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    result = block_wald_test(h, torch.arange(500).reshape(-1, 50))  # 10 blocks, 8 moments
    assert not result.ran and result.df == 0 and "blocks" in result.note and math.isnan(result.statistic)


def test_block_hsic_level_and_power_on_time_series():
    g = torch.Generator().manual_seed(3)
    n = 4000
    table_rows = torch.arange(n)
    members = torch.arange(n).reshape(-1, 50)
    p_null, p_alt = [], []
    for rep in range(30):
        x = _ar_series(n, 2, 0.9, g)
        y = _ar_series(n, 1, 0.9, g)
        psi = KernelFeatureMap.fit(x, seed=rep)(x)
        phi = KernelFeatureMap.fit(y, num_features=20, seed=rep + 100)(y)
        p_null.append(block_hsic_test(phi, psi, table_rows, members)[1])
        y_dep = y + 0.3 * x[:, :1] ** 2
        phi_dep = KernelFeatureMap.fit(y_dep, num_features=20, seed=rep + 100)(y_dep)
        p_alt.append(block_hsic_test(phi_dep, psi, table_rows, members)[1])
    assert np.mean(np.array(p_null) <= 0.05) <= 0.15  # 30 tests at 0.05
    assert np.mean(np.array(p_alt) <= 0.05) >= 0.8


def test_blocks_never_cross_an_episode_and_have_equal_size():
    lengths = torch.tensor([7, 12, 3])
    episode = torch.repeat_interleave(torch.arange(3), lengths)
    step = torch.cat([torch.arange(int(n)) for n in lengths])
    table = EpisodeTable(torch.zeros(22, 1), torch.zeros(22, 1), episode, step, torch.arange(22), lengths)
    rows = table.lagged_rows(2)
    blocks = table.blocks(rows, first_step=2, block_length=4)
    assert blocks.shape == (3, 4)  # episode 0: 5 usable rows -> 1 block, episode 1: 10 -> 2, episode 2: 1 -> 0
    for b in blocks:
        assert episode[rows[b]].unique().numel() == 1
        assert torch.all(torch.diff(step[rows[b]]) == 1)


def test_bonferroni():
    assert bonferroni([0.01, 0.2]) == 0.02
    assert bonferroni([0.6, 0.9]) == 1.0
    assert math.isnan(bonferroni([math.nan]))
