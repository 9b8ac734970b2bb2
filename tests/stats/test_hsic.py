"""Tests of c2l_rl.stats.hsic: exactness against dense formulas, calibration, power, validation, determinism."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import integrate, optimize, stats

import c2l_rl.stats.hsic as hsic_module
from c2l_rl.stats.hsic import (
    MAX_EXACT_N,
    MAX_PERMUTATION_N,
    HSICResult,
    KernelFeatureMap,
    hsic_test,
    hsic_test_features,
    hsic_test_many,
)

torch.set_num_threads(1)


def _independent_pair(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Multivariate, non-Gaussian, independent x [n, 3] and y [n, 2]."""
    x = np.c_[rng.standard_normal(n), rng.laplace(size=n), rng.uniform(size=n)]
    y = np.c_[rng.exponential(size=n), rng.standard_t(5, size=n)]
    return x, y


def _nonlinear_pair(rng: np.random.Generator, n: int, strength: float = 0.12):
    """y depends on x only through x0^2: zero correlation, weak dependence."""
    x = rng.standard_normal((n, 2))
    y = np.c_[strength * (x[:, 0] ** 2 - 1.0) + rng.standard_normal(n), rng.standard_normal(n)]
    return x, y


def _linear_pair(rng: np.random.Generator, n: int, strength: float = 0.08):
    """Weak linear dependence between non-Gaussian variables (Laplace cause, uniform noise)."""
    x = rng.laplace(size=(n, 2))
    y = np.c_[strength * x[:, 0] + math.sqrt(3.0) * rng.uniform(-1.0, 1.0, n), rng.standard_normal(n)]
    return x, y


def _dense_gretton(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Dense reference of Gretton et al. (2008)'s Gamma test (H K H, all pairs for the widths)."""
    n = x.shape[0]
    zx, zy = [(a - a.mean(0)) / a.std(0) for a in (x, y)]
    grams = []
    for z in (zx, zy):
        sq = ((z[:, None, :] - z[None, :, :]) ** 2).sum(-1)
        pairs = np.sort(np.sqrt(sq[np.triu_indices(n, 1)]))
        width = pairs[(pairs.size - 1) // 2]  # lower median, as torch.median
        grams.append(np.exp(-sq / (2 * width**2)))
    k, l = grams
    h = np.eye(n) - 1.0 / n
    kc, lc = h @ k @ h, h @ l @ h
    stat = (kc * lc).sum() / n
    v = (kc * lc / 6) ** 2
    v = (v.sum() - np.trace(v)) / n / (n - 1) * 72 * (n - 4) * (n - 5) / n / (n - 1) / (n - 2) / (n - 3)
    mu_x, mu_y = [(g.sum() - np.trace(g)) / n / (n - 1) for g in (k, l)]
    mean = (1 + mu_x * mu_y - mu_x - mu_y) / n
    return stat, stats.gamma.sf(stat, mean**2 / v, scale=v * n / mean)


# --------------------------------------------------------------------------------------------------
# Exactness of the computations
# --------------------------------------------------------------------------------------------------


def test_gamma_matches_dense_reference_and_blocked_path(monkeypatch):
    rng = np.random.default_rng(0)
    x, _ = _nonlinear_pair(rng, 300)
    y = np.c_[x[:, 0] ** 2 + 2.0 * rng.standard_normal(300), rng.standard_normal(300)]
    ref_stat, ref_p = _dense_gretton(x, y)
    whole = hsic_test(x, y, method="gamma")
    assert whole.statistic == pytest.approx(ref_stat, rel=1e-10)
    assert whole.p_value == pytest.approx(ref_p, rel=1e-8)
    monkeypatch.setattr(hsic_module, "_BLOCK_ELEMENTS", 300 * 37)  # 9 row blocks, two passes
    blocked = hsic_test(x, y, method="gamma")
    assert blocked.statistic == pytest.approx(ref_stat, rel=1e-10)
    assert blocked.p_value == pytest.approx(ref_p, rel=1e-8)


def test_nystrom_on_all_rows_reproduces_exact_statistic():
    # With every row a landmark, Phi Phi^T = K, so the feature statistic is the exact one.
    rng = np.random.default_rng(1)
    x = rng.standard_normal((150, 2))
    y = np.c_[np.sin(2 * x[:, 0]) + 0.5 * rng.standard_normal(150)]
    exact = hsic_test(x, y, method="gamma", bandwidth=1.5)
    full = hsic_test(x, y, method="nystrom", num_features=150, bandwidth=1.5, seed=0)
    assert full.statistic == pytest.approx(exact.statistic, rel=1e-3)


def test_rff_features_approximate_gaussian_kernel():
    x = torch.randn(200, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    fmap = KernelFeatureMap.fit(x, kind="rff", num_features=20_000, bandwidth=2.0, seed=0)
    z = (x - x.mean(0)) / x.std(0, correction=0)
    kernel = torch.exp(-torch.cdist(z, z) ** 2 / (2 * 2.0**2))
    phi = fmap(x).double()
    assert (phi @ phi.T - kernel).abs().max() < 0.05


def test_feature_path_matches_hsic_test():
    rng = np.random.default_rng(3)
    x, y = _nonlinear_pair(rng, 3000, strength=0.3)
    direct = hsic_test(x, y, method="nystrom", seed=11)
    seed_x, _, seed_y = hsic_module._spawn_seeds(11, 3)  # hsic_test's seeds: x, permutations, y
    phi = KernelFeatureMap.fit(x, seed=seed_x)(x)
    psi = KernelFeatureMap.fit(y, seed=seed_y)(y)
    via_features = hsic_test_features(phi, psi)
    # equal up to float32 rounding (hsic_test may project covariances instead of rows)
    assert via_features.statistic == pytest.approx(direct.statistic, rel=1e-3)
    assert via_features.p_value == pytest.approx(direct.p_value, rel=1e-2)
    assert direct.reject and via_features.reject


@pytest.mark.parametrize("method", ["gamma", "nystrom", "rff", "permutation"])
def test_many_equals_single_tests(method):
    rng = np.random.default_rng(4)
    x, y0 = _nonlinear_pair(rng, 400, strength=0.5)
    ys = [y0, rng.standard_normal((400, 3)), rng.standard_normal(400)]
    kwargs = {"num_permutations": 50} if method == "permutation" else {}
    many = hsic_test_many(x, ys, method=method, seed=5, **kwargs)
    assert many[0] == hsic_test(x, y0, method=method, seed=5, **kwargs)
    assert [r.method for r in many] == [method] * 3
    assert many[0].reject and not many[1].reject


def _mixture_sf(stat: float, weights: np.ndarray) -> float:
    """Exact P(sum_i w_i z_i^2 > stat) by Imhof's (1961) inversion of the characteristic function."""
    weights = weights[weights > 1e-12 * weights.max()]

    def integrand(u: float) -> float:
        theta = 0.5 * np.arctan(weights * u).sum() - 0.5 * stat * u
        log_rho = 0.25 * np.log1p((weights * u) ** 2).sum()
        return math.sin(theta) * math.exp(-log_rho) / u

    value, _ = integrate.quad(integrand, 0.0, np.inf, limit=2000, epsabs=1e-13)
    return 0.5 + value / math.pi


def test_three_cumulant_null_matches_exact_mixture_tail():
    # The null is sum_pq lambda_p eta_q z_pq^2 over the eigenvalues of the two feature covariances:
    # the reported moments must be its moments, and the three-cumulant tail must follow its exact
    # tail (and beat the two-moment Gamma fit, which is liberal in the far tail).
    n = 2000
    rng = np.random.default_rng(5)
    x, y = (torch.from_numpy(a) for a in _independent_pair(rng, n))
    result = hsic_test(x, y, method="nystrom", num_features=30, seed=0)
    seed_x, _, seed_y = hsic_module._spawn_seeds(0, 3)
    fmap_x = KernelFeatureMap.fit(x, num_features=30, seed=seed_x)
    fmap_y = KernelFeatureMap.fit(y, num_features=30, seed=seed_y)
    eig_x = np.linalg.eigvalsh(np.cov(fmap_x(x).double().numpy().T, bias=True))
    eig_y = np.linalg.eigvalsh(np.cov(fmap_y(y).double().numpy().T, bias=True))
    weights = np.outer(eig_x, eig_y).ravel().clip(min=0.0) * n / (n - 1)
    # (to float32 rounding: hsic_test may project the covariances rather than the rows)
    assert result.null_mean == pytest.approx(weights.sum(), rel=1e-3)
    assert result.null_variance == pytest.approx(2 * (weights**2).sum(), rel=1e-3)

    centred_x, centred_y = hsic_module._centre((fmap_x(x), None)), hsic_module._centre((fmap_y(y), None))
    mean, var = weights.sum(), 2 * (weights**2).sum()
    for level, tolerance in ((0.05, 0.03), (0.01, 0.05), (0.001, 0.15)):
        critical = optimize.brentq(lambda s: _mixture_sf(s, weights) - level, mean, mean + 40 * math.sqrt(var))
        p_value, _, _ = hsic_module._three_cumulant_result(critical, centred_x, centred_y, n)
        gamma_fit = stats.gamma.sf(critical, mean**2 / var, scale=var / mean)
        assert p_value == pytest.approx(level, rel=tolerance), f"tail {level}: three-cumulant p-value {p_value:.5f}"
        assert abs(p_value - level) < abs(gamma_fit - level)


def test_constant_input_never_rejects():
    rng = np.random.default_rng(6)
    x = rng.standard_normal((200, 2))
    for method in ("gamma", "nystrom", "rff", "permutation"):
        result = hsic_test(x, np.full(200, 3.0), method=method, seed=0)
        assert result.p_value == pytest.approx(1.0) and not result.reject


def test_discrete_data_gets_a_positive_width_and_is_tested():
    # 90% zeros: most pairwise distances are 0, so the width falls back to the positive pairs' median.
    rng = np.random.default_rng(13)
    x = (rng.uniform(size=1500) < 0.1).astype(float)
    y = x + rng.standard_normal(1500)
    for method in ("gamma", "nystrom"):
        result = hsic_test(x, y, method=method, seed=0)
        assert result.bandwidth_x > 0 and result.reject
    assert not hsic_test(x, rng.standard_normal(1500), method="nystrom", seed=0).reject


def test_permutation_p_value_is_a_valid_fraction():
    rng = np.random.default_rng(14)
    x, y = _nonlinear_pair(rng, 200, strength=3.0)
    result = hsic_test(x, y, method="permutation", num_permutations=99, seed=0)
    assert result.p_value == pytest.approx(0.01) and result.num_permutations == 99  # (1 + 0) / (1 + 99)
    assert result.null_mean > 0 and result.null_variance > 0 and result.statistic > result.null_mean


def test_standardisation_makes_tests_scale_invariant():
    rng = np.random.default_rng(7)
    x, y = _nonlinear_pair(rng, 500, strength=0.4)
    base = hsic_test(x, y, method="gamma")
    moved = hsic_test(x * np.array([100.0, 0.01]) + 5.0, -3.0 * y + 1.0, method="gamma")
    assert moved.statistic == pytest.approx(base.statistic, rel=1e-8)
    assert moved.p_value == pytest.approx(base.p_value, rel=1e-6)


# --------------------------------------------------------------------------------------------------
# Calibration (level under independence) and power
# --------------------------------------------------------------------------------------------------


def _null_p_values(method: str, n: int, reps: int, seed: int, **kwargs) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p_values = []
    for rep in range(reps):
        x, y = _independent_pair(rng, n)
        p_values.append(hsic_test(x, y, method=method, seed=rep, **kwargs).p_value)
    return np.array(p_values)


@pytest.mark.slow
@pytest.mark.parametrize(
    "method, n, reps, seed, kwargs",
    [
        ("nystrom", 2000, 800, 101, {}),
        # For time: RFF with 200 columns (the default 500 measured 0.052 over 3000 reps at n=2000), and
        # the O(n^2) exact methods at smaller n: gamma at n=500 (it measured 0.059 at n=2000 over 1500
        # reps: liberal), permutation at n=200 (exact at any n by construction).
        ("rff", 2000, 600, 102, {"num_features": 200}),
        ("gamma", 500, 1000, 103, {}),
        ("permutation", 200, 600, 104, {"num_permutations": 200}),
    ],
)
@pytest.mark.slow
def test_level_at_alpha_005(method, n, reps, seed, kwargs):
    # 600-1000 repetitions: the band [0.03, 0.07] is about +-2.5 standard errors of the rate
    p_values = _null_p_values(method, n, reps, seed=seed, **kwargs)
    rate = float((p_values <= 0.05).mean())
    assert 0.03 <= rate <= 0.07, f"{method}: rejection rate {rate:.3f} under independence at alpha=0.05"
    if method != "permutation":  # permutation p-values are discrete (multiples of 1/201) and exact anyway
        assert stats.kstest(p_values, "uniform").pvalue > 0.01, f"{method}: null p-values are not uniform"


@pytest.mark.slow
def test_nystrom_level_at_small_alpha():
    # 2500 tests at alpha=0.01: expected 25 rejections, sd 5; the band is about +-2.5 sd.
    rate = float((_null_p_values("nystrom", 500, 2500, seed=200) <= 0.01).mean())
    assert 0.0045 <= rate <= 0.0165, f"nystrom: rejection rate {rate:.4f} under independence at alpha=0.01"


@pytest.mark.slow
@pytest.mark.parametrize("make_pair", [_nonlinear_pair, _linear_pair], ids=["nonlinear", "linear"])
def test_feature_test_power_matches_exact(make_pair):
    # one exact test per sample, shared by both feature methods
    rng = np.random.default_rng(300)
    methods = ("nystrom", "rff")
    exact, fast = [], {m: [] for m in methods}
    for rep in range(300):
        x, y = make_pair(rng, 1000)
        exact.append(hsic_test(x, y, method="gamma", seed=rep).reject)
        for method in methods:
            fast[method].append(hsic_test(x, y, method=method, seed=rep).reject)
    power_exact = np.mean(exact)
    assert 0.3 <= power_exact <= 0.8, f"alternative should be weak but detectable, exact power {power_exact:.3f}"
    for method in methods:
        power_fast = np.mean(fast[method])
        assert abs(power_fast - power_exact) <= 0.05, f"{method} power {power_fast:.3f} vs exact {power_exact:.3f}"


# --------------------------------------------------------------------------------------------------
# Determinism, input handling, validation
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["gamma", "nystrom", "rff", "permutation"])
def test_same_seed_same_result(method):
    rng = np.random.default_rng(8)
    x, y = _independent_pair(rng, 1500)  # n > 500: the median subsample is random too
    kwargs = {"num_permutations": 30} if method == "permutation" else {}
    first = hsic_test(x, y, method=method, seed=123, **kwargs)
    assert hsic_test(x, y, method=method, seed=123, **kwargs) == first
    assert isinstance(first, HSICResult) and first.n == 1500 and first.method == method
    if method != "gamma":
        assert hsic_test(x, y, method=method, seed=124, **kwargs).p_value != first.p_value


def test_torch_numpy_and_1d_inputs_agree():
    rng = np.random.default_rng(9)
    x, y = _nonlinear_pair(rng, 400, strength=0.3)
    ref = hsic_test(x[:, 0], y[:, :1], method="nystrom", seed=0)
    assert hsic_test(torch.from_numpy(x[:, :1]).float(), torch.from_numpy(y[:, 0]), method="nystrom", seed=0).p_value \
        == pytest.approx(ref.p_value, rel=1e-4)


def test_auto_runs_nystrom():
    rng = np.random.default_rng(10)
    x, y = _independent_pair(rng, 500)
    auto = hsic_test(x, y, alpha=0.01, seed=0)
    assert auto.method == "nystrom" and auto == hsic_test(x, y, method="nystrom", alpha=0.01, seed=0)
    assert auto.null == "three_cumulant" and auto.num_features == 100


@pytest.mark.parametrize(
    "x, y, message",
    [
        (np.ones((50, 2)), np.ones(49), "same number of rows"),
        (np.ones((10, 2)), np.ones(10), "at least 20"),
        (np.ones((50, 2, 2)), np.ones(50), r"shape \[n\] or \[n, d\]"),
        (np.ones((50, 0)), np.ones(50), "at least one column"),
        (np.r_[np.ones(49), np.nan], np.ones(50), "NaN/inf"),
        (np.ones(50), np.r_[np.inf, np.ones(49)], "NaN/inf"),
        (np.array(["a"] * 50), np.ones(50), "numbers"),
        (np.ones(50) * 1j, np.ones(50), "real-valued"),
    ],
)
def test_invalid_data_raises(x, y, message):
    with pytest.raises(ValueError, match=message):
        hsic_test(x, y)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"method": "hsic"}, "method must be one of"),
        ({"alpha": 0.0}, "alpha"),
        ({"alpha": 1.5}, "alpha"),
        ({"bandwidth": -1.0}, "bandwidth"),
        ({"bandwidth": "mean"}, "bandwidth"),
        ({"bandwidth": (1.0, 2.0, 3.0)}, "bandwidth"),
        ({"method": "rff", "num_features": 101}, "even"),
        ({"method": "nystrom", "num_features": 0}, "integer >= 1"),
        ({"method": "nystrom", "num_features": 101}, "num_features <= n"),
        ({"method": "gamma", "num_features": 50}, "nystrom"),
        ({"method": "permutation", "num_permutations": 0}, "integer >= 1"),
        ({"seed": -1}, "seed"),
    ],
)
def test_invalid_options_raise(kwargs, message):
    rng = np.random.default_rng(11)
    x, y = _independent_pair(rng, 100)
    with pytest.raises(ValueError, match=message):
        hsic_test(x, y, **kwargs)


def test_size_limits_of_exact_methods():
    big = np.zeros((MAX_EXACT_N + 1, 1))
    with pytest.raises(ValueError, match="limited to n <= 20000"):
        hsic_test(big, big, method="gamma")
    medium = np.zeros((MAX_PERMUTATION_N + 1, 1))
    with pytest.raises(ValueError, match="method='nystrom'"):
        hsic_test(medium, medium, method="permutation")


def test_feature_api_validation():
    rng = np.random.default_rng(12)
    x, y = _independent_pair(rng, 100)
    fmap = KernelFeatureMap.fit(x, seed=0)
    with pytest.raises(ValueError, match="3 columns"):
        fmap(y)
    with pytest.raises(ValueError, match="kind"):
        KernelFeatureMap.fit(x, kind="laplace")
    with pytest.raises(ValueError, match="same number of rows"):
        hsic_test_features(fmap(x), fmap(x)[:50])
    with pytest.raises(ValueError, match="NaN/inf"):
        hsic_test_features(fmap(x), torch.full((100, 4), math.nan))
    with pytest.raises(ValueError, match="non-empty list"):
        hsic_test_many(x, [])
    with pytest.raises(ValueError, match="non-empty list"):
        hsic_test_many(x, y)
    with pytest.raises(ValueError, match=r"ys\[1\]"):
        hsic_test_many(x, [y, y[:50]])
