"""The held-out reduced-form criterion and the standard-error rule of regression='auto'."""
from __future__ import annotations

import math

import pytest
import torch

from c2l_rl.stats.model_selection import (PENALTIES, RegressionSelection, candidate_name, heldout_reduced_form_losses,
                                          select_regression)


def _data(nonlinear: bool, seed: int, n: int = 6000):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(n, 2, dtype=torch.float64, generator=g)
    u = torch.randn(n, 1, dtype=torch.float64, generator=g)
    s = z + 0.5 * u + 0.3 * torch.randn(n, 2, dtype=torch.float64, generator=g)  # confounded regressor
    W = torch.cat([z, z ** 2, z[:, :1] * z[:, 1:]], 1)
    X = torch.cat([s, s ** 2], 1)
    a = (s ** 2)[:, :1] if nonlinear else s[:, :1] - s[:, 1:]
    a = a + u + 0.3 * torch.randn(n, 1, dtype=torch.float64, generator=g)
    return W, X, a, torch.arange(n) // 300 % 2, torch.arange(n) // 300


def test_losses_are_held_out_and_ordered_like_the_penalties():
    W, X, a, fold, _ = _data(False, 0)
    losses = heldout_reduced_form_losses(W, X, a, fold, num_linear=2)
    assert list(losses) == [candidate_name(p) for p in PENALTIES] and list(losses)[0] == "linear"
    # held out: fold 1's prediction p comes from the fit on fold 0, so it does not move when fold 1's actions
    # do: with targets 0 there the loss is p^2, with a + 5 it is (a + 5 - p)^2 = (a - p)^2 + 10 (a - p) + 25
    zero = heldout_reduced_form_losses(W, X, torch.where(fold[:, None] == 1, 0.0, a), fold, num_linear=2,
                                       penalties=(math.inf,))["linear"][fold == 1]
    shifted = heldout_reduced_form_losses(W, X, torch.where(fold[:, None] == 1, a + 5.0, a), fold, num_linear=2,
                                          penalties=(math.inf,))["linear"][fold == 1]
    p_hat = a[fold == 1, 0] - (shifted - losses["linear"][fold == 1] - 25.0) / 10.0
    assert torch.allclose(p_hat.pow(2), zero, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_rule_picks_the_true_class_under_confounding(seed):
    for nonlinear in (False, True):
        W, X, a, fold, cluster = _data(nonlinear, seed)
        sel = select_regression(heldout_reduced_form_losses(W, X, a, fold, num_linear=2), cluster, lag=3,
                                num_folds=2)
        assert isinstance(sel, RegressionSelection)
        assert sel.chosen == ("kernel" if nonlinear else "linear"), sel.summary()
        assert sel.lag == 3 and sel.num_folds == 2 and "2-SE rule" in sel.summary()


def test_validation():
    W, X, a, fold, cluster = _data(False, 0, n=600)
    with pytest.raises(ValueError, match="num_linear"):
        heldout_reduced_form_losses(W, X, a, fold, num_linear=9)
    with pytest.raises(ValueError, match="two folds"):
        heldout_reduced_form_losses(W, X, a, torch.zeros(600, dtype=torch.long), num_linear=2)
    with pytest.raises(ValueError, match="rows"):
        heldout_reduced_form_losses(W[:10], X, a, fold, num_linear=2)
    bad = a.clone()
    bad[0] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        heldout_reduced_form_losses(W, X, bad, fold, num_linear=2)
    with pytest.raises(ValueError, match="penalties"):
        heldout_reduced_form_losses(W, X, a, fold, num_linear=2, penalties=(0.0,))
    with pytest.raises(ValueError, match="at least one"):
        select_regression({}, cluster, lag=1)
    with pytest.raises(ValueError, match="se_multiplier"):
        select_regression({"linear": torch.zeros(600)}, cluster, lag=1, se_multiplier=-1)
    with pytest.raises(ValueError, match="shape"):
        select_regression({"linear": torch.zeros(5)}, cluster, lag=1)
