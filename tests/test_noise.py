"""c2l_rl.noise: standardised distributions and the k-TCN confounding process."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from c2l_rl import ConfoundingNoise, make_env
from c2l_rl.noise import (
    DEFAULT_SHAPE_PARAMS,
    DISTRIBUTIONS,
    confounded_action_noise,
    sample_noise,
    tcn_autocorrelation,
    tcn_noise,
    validate_distribution,
)

N = 200_000


def _sample_autocorrelation(x: np.ndarray, max_lag: int) -> np.ndarray:
    x = x - x.mean()
    acov = np.array([x[: x.size - lag] @ x[lag:] / (x.size - lag) for lag in range(max_lag + 1)])
    return acov / acov[0]


@pytest.mark.parametrize("distribution", DISTRIBUTIONS)
def test_every_distribution_is_standardised(distribution):
    x = sample_noise(np.random.default_rng(0), distribution, (N,))
    assert x.dtype == np.float64 and x.shape == (N,)
    # the standard error of the mean is 1/sqrt(N) = 0.0022; of the variance sqrt((kurtosis - 1) / N),
    # at most ~0.009 here (student_t with df=5 has the heaviest tails: excess kurtosis 6)
    assert abs(x.mean()) < 0.01
    assert abs(x.var() - 1.0) < 0.05


@pytest.mark.parametrize("distribution", DISTRIBUTIONS)
def test_standardize_false_gives_the_raw_distribution(distribution):
    params = DEFAULT_SHAPE_PARAMS[distribution]
    raw = sample_noise(np.random.default_rng(1), distribution, (20_000,), standardize=False)
    std = sample_noise(np.random.default_rng(1), distribution, (20_000,))
    # the same draws, only shifted and scaled: perfectly correlated
    assert np.corrcoef(raw, std)[0, 1] == pytest.approx(1.0, abs=1e-12)
    if distribution == "exponential":
        assert raw.min() >= 0 and raw.mean() == pytest.approx(1.0, abs=0.03)
    if distribution == "beta":
        assert 0 <= raw.min() and raw.max() <= 1
        assert raw.mean() == pytest.approx(params["a"] / (params["a"] + params["b"]), abs=0.01)


def test_shapes_differ_as_documented():
    rng = np.random.default_rng(2)
    skew = {d: stats.skew(sample_noise(rng, d, (N,))) for d in ("normal", "gamma", "exponential", "uniform")}
    assert abs(skew["normal"]) < 0.03 and abs(skew["uniform"]) < 0.03
    assert skew["gamma"] == pytest.approx(2 / np.sqrt(2.0), abs=0.1)  # gamma(k): 2 / sqrt(k)
    assert skew["exponential"] == pytest.approx(2.0, abs=0.15)


def test_shape_parameters_change_the_distribution():
    a = sample_noise(np.random.default_rng(3), "gamma", (N,), params={"shape": 50.0})
    assert abs(stats.skew(a)) < 0.5  # gamma(50) is close to normal, gamma(2) is not
    assert validate_distribution("student_t", {"df": 7}) == {"df": 7.0}


def test_same_seed_same_draws():
    a = sample_noise(np.random.default_rng(5), "laplace", (10,))
    b = sample_noise(np.random.default_rng(5), "laplace", (10,))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, sample_noise(np.random.default_rng(6), "laplace", (10,)))


@pytest.mark.parametrize(("duration", "weights"), [(1, None), (2, None), (3, None), (3, (0.5, 1.0, -2.0))])
def test_tcn_process_has_the_stated_autocorrelation(duration, weights):
    n = tcn_noise(np.random.default_rng(7), "laplace", N, duration=duration, weights=weights)
    w = np.ones(duration) if weights is None else np.asarray(weights)
    assert n.shape == (N,)
    assert abs(n.mean()) < 0.02 * np.sqrt(w @ w)
    assert n.var() == pytest.approx(w @ w, rel=0.03)
    expected = tcn_autocorrelation(w, max_lag=duration + 2)
    assert np.all(expected[duration:] == 0) and expected[0] == 1
    # each sample autocorrelation has standard error ~ 1/sqrt(N) = 0.0022
    np.testing.assert_allclose(_sample_autocorrelation(n, duration + 2), expected, atol=0.012)


def test_tcn_process_is_the_moving_sum_of_its_confounders():
    rng_u, rng_n = np.random.default_rng(8), np.random.default_rng(8)
    u = sample_noise(rng_u, "uniform", (6 + 2,))  # two pre-series confounders for d = 3
    n = tcn_noise(rng_n, "uniform", 6, duration=3, weights=(1.0, 2.0, 3.0))
    # n_t = u_t + 2 u_{t-1} + 3 u_{t-2}, with u_t at index t + 2
    expected = [u[t + 2] + 2 * u[t + 1] + 3 * u[t] for t in range(6)]
    np.testing.assert_allclose(n, expected, rtol=1e-12)


def test_invalid_inputs_raise_clear_errors():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="Unknown distribution 'cauchy'"):
        sample_noise(rng, "cauchy", (3,))
    with pytest.raises(ValueError, match="no parameter 'df'"):
        validate_distribution("normal", {"df": 3})
    with pytest.raises(ValueError, match="df > 2"):
        sample_noise(rng, "student_t", (3,), params={"df": 2})
    with pytest.raises(ValueError, match="numpy Generator"):
        sample_noise(0, "normal", (3,))
    with pytest.raises(ValueError, match="duration must be an integer >= 1"):
        tcn_noise(rng, "normal", 10, duration=0)
    with pytest.raises(ValueError, match="2 finite coefficients"):
        tcn_noise(rng, "normal", 10, duration=2, weights=(1.0,))
    with pytest.raises(ValueError, match="max_lag"):
        tcn_autocorrelation([1.0], max_lag=-1)


@pytest.mark.parametrize("shared", [True, False])
def test_confounded_action_noise_has_the_law_of_the_transforms_noise(shared):
    """Fresh offline draws have the variance and autocovariance of what ConfoundingNoise adds on an env, with the
    i.i.d. action noise on top and one confounder per dimension when not shared."""
    transform = ConfoundingNoise(3, distribution="laplace", scale=0.4, weights=[1.0, 0.5, 0.25],
                                 action_noise_scale=0.2, shared=shared, seed=0)
    env = make_env("Linear", seed=0, batch_size=[100]).append_transform(transform)
    online = env.rollout(200, env.base_env.expert_policy())["confounding_noise"].double().numpy()  # [B, T, da]
    da = online.shape[-1]
    offline = confounded_action_noise(transform.config, 2000, 10, da, seed=1).astype(np.float64)
    variance = 0.16 * (1 + 0.25 + 0.0625) + 0.04
    lag1 = 0.16 * (0.5 + 0.125)
    for draws in (online, offline):
        x_t, x_next = draws[:, :-1].reshape(-1, da), draws[:, 1:].reshape(-1, da)
        assert np.allclose(x_t.var(0), variance, rtol=0.06)
        assert np.allclose((x_t * x_next).mean(0), lag1, atol=0.02)
    cross = (offline[..., 0] * offline[..., 1]).mean()
    assert abs(cross - (variance - 0.04 if shared else 0.0)) < 0.02  # the dims share the confounder, not e_t
    with pytest.raises(ValueError, match="config"):
        confounded_action_noise({"scale": 1.0}, 1, 1, 1, seed=0)
    with pytest.raises(ValueError, match="seed"):
        confounded_action_noise(transform.config, 1, 1, 1, seed=-1)
