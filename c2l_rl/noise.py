"""Standardised noise distributions shared by the confounders and the ``Linear`` env, and the k-TCN process.

:func:`sample_noise` draws from :data:`DISTRIBUTIONS`, centred and scaled to mean 0 and variance 1, so that
``scale`` alone sets the noise level and the shape is what changes between settings (:func:`validate_distribution`,
:data:`DEFAULT_SHAPE_PARAMS`). :func:`tcn_noise` draws the k-TCN confounding process ``sum_{j<d} c_j u_{t-j}`` on
its own, and :func:`tcn_autocorrelation` gives its autocorrelation, zero from lag ``d`` on.

Design (why non-Gaussian shapes, why ``k >= d - 1``): docs/design.md#noise-distributions-and-the-k-tcn-process.

Examples:
    >>> import numpy as np
    >>> from c2l_rl.noise import sample_noise, tcn_autocorrelation
    >>> x = sample_noise(np.random.default_rng(0), "laplace", (100_000,))
    >>> bool(abs(x.mean()) < 0.02 and abs(x.var() - 1) < 0.03)
    True
    >>> tcn_autocorrelation([1.0, 1.0], max_lag=3).tolist()
    [1.0, 0.5, 0.0, 0.0]
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from c2l_rl.validation import check_int

__all__ = [
    "DISTRIBUTIONS",
    "confounded_action_noise",
    "DEFAULT_SHAPE_PARAMS",
    "sample_noise",
    "tcn_autocorrelation",
    "tcn_noise",
    "validate_distribution",
]

#: Default shape parameters of each distribution (before standardisation).
DEFAULT_SHAPE_PARAMS: dict[str, dict[str, float]] = {
    "normal": {},
    "uniform": {},
    "gamma": {"shape": 2.0},
    "exponential": {},
    "lognormal": {"sigma": 0.5},
    "beta": {"a": 2.0, "b": 5.0},
    "laplace": {},
    "student_t": {"df": 5.0},
}

DISTRIBUTIONS: tuple[str, ...] = tuple(DEFAULT_SHAPE_PARAMS)


def _normal(rng, size, p):
    return rng.standard_normal(size), 0.0, 1.0


def _uniform(rng, size, p):
    return rng.uniform(-1.0, 1.0, size), 0.0, math.sqrt(1.0 / 3.0)


def _gamma(rng, size, p):
    k = p["shape"]
    return rng.gamma(k, 1.0, size), k, math.sqrt(k)


def _exponential(rng, size, p):
    return rng.exponential(1.0, size), 1.0, 1.0


def _lognormal(rng, size, p):
    s2 = p["sigma"] ** 2
    mean = math.exp(s2 / 2)
    std = math.sqrt((math.exp(s2) - 1.0) * math.exp(s2))
    return rng.lognormal(0.0, p["sigma"], size), mean, std


def _beta(rng, size, p):
    a, b = p["a"], p["b"]
    mean = a / (a + b)
    std = math.sqrt(a * b / ((a + b) ** 2 * (a + b + 1)))
    return rng.beta(a, b, size), mean, std


def _laplace(rng, size, p):
    return rng.laplace(0.0, 1.0, size), 0.0, math.sqrt(2.0)


def _student_t(rng, size, p):
    df = p["df"]
    if df <= 2:
        raise ValueError(f"student_t needs df > 2 for a finite variance, got df={df}.")
    return rng.standard_t(df, size), 0.0, math.sqrt(df / (df - 2.0))


_SAMPLERS: dict[str, Callable[[np.random.Generator, Any, dict[str, float]], tuple[Any, float, float]]] = {
    "normal": _normal,
    "uniform": _uniform,
    "gamma": _gamma,
    "exponential": _exponential,
    "lognormal": _lognormal,
    "beta": _beta,
    "laplace": _laplace,
    "student_t": _student_t,
}


def validate_distribution(distribution: str, params: Mapping[str, float] | None = None) -> dict[str, float]:
    """Checks a distribution name and returns its full shape-parameter dict.

    Raises:
        ValueError: for an unknown name or unknown shape parameters.

    Examples:
        >>> validate_distribution("gamma", {"shape": 3})
        {'shape': 3.0}
    """
    if distribution not in _SAMPLERS:
        raise ValueError(
            f"Unknown distribution {distribution!r}; choose one of {', '.join(DISTRIBUTIONS)}."
        )
    full = dict(DEFAULT_SHAPE_PARAMS[distribution])
    for key, value in (params or {}).items():
        if key not in full:
            raise ValueError(
                f"Distribution {distribution!r} has no parameter {key!r}; "
                f"its parameters are {sorted(full) or 'none'}."
            )
        full[key] = float(value)
    return full


def sample_noise(
    rng: np.random.Generator,
    distribution: str,
    size: int | Sequence[int],
    *,
    standardize: bool = True,
    params: Mapping[str, float] | None = None,
) -> np.ndarray:
    """Draws i.i.d. samples, centred and scaled to unit variance when ``standardize``.

    Args:
        rng: the numpy generator to draw from.
        distribution: one of :data:`DISTRIBUTIONS`.
        size: output shape.
        standardize: centre and scale to mean 0, variance 1.
        params: overrides of :data:`DEFAULT_SHAPE_PARAMS`.

    Returns:
        a float64 array of shape ``size``.

    Examples:
        >>> sample_noise(np.random.default_rng(0), "uniform", (2, 3)).shape
        (2, 3)
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy Generator (np.random.default_rng(seed)); got {type(rng).__name__}.")
    full = validate_distribution(distribution, params)
    x, mean, std = _SAMPLERS[distribution](rng, size, full)
    x = np.asarray(x, dtype=np.float64)
    if standardize:
        x = (x - mean) / std
    return x


def _tcn_weights(duration: int, weights: Sequence[float] | None) -> np.ndarray:
    duration = check_int("duration", duration, minimum=1)
    if weights is None:
        return np.ones(duration)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.size != duration or not np.isfinite(w).all() or not (w != 0).any():
        raise ValueError(
            f"weights must be {duration} finite coefficients c_0..c_{duration - 1}, not all zero; got {list(weights)}."
        )
    return w


def tcn_noise(
    rng: np.random.Generator,
    distribution: str,
    num_steps: int,
    *,
    duration: int,
    weights: Sequence[float] | None = None,
    params: Mapping[str, float] | None = None,
) -> np.ndarray:
    """A k-TCN confounding series ``n_t = sum_{j<d} c_j u_{t-j}`` with i.i.d. standardised ``u``.

    Each confounder ``u_t`` acts on ``d = duration`` consecutive steps. The ``d - 1`` pre-series
    confounders ``u_{-1}, ..., u_{-(d-1)}`` are drawn too, so the series is stationary from ``t = 0``
    (as in :class:`c2l_rl.ConfoundingNoise`).

    Args:
        rng: the numpy generator to draw from.
        distribution: the distribution of ``u`` (one of :data:`DISTRIBUTIONS`).
        num_steps: length of the series.

    Keyword Args:
        duration: ``d >= 1``, the number of steps each confounder persists.
        weights: the coefficients ``c_0, ..., c_{d-1}`` (default all ones).
        params: shape-parameter overrides of the distribution.

    Returns:
        A float64 array ``[num_steps]`` with mean 0 and variance ``sum_j c_j^2``.

    Examples:
        >>> n = tcn_noise(np.random.default_rng(0), "normal", 5, duration=2)
        >>> n.shape
        (5,)
    """
    num_steps = check_int("num_steps", num_steps, minimum=1)
    w = _tcn_weights(duration, weights)
    u = sample_noise(rng, distribution, (num_steps + w.size - 1,), params=params)
    # n_t = sum_j c_j u_{t-j}: u[t + d - 1] is u_t, so a valid convolution with c gives n_0..n_{T-1}
    return np.convolve(u, w, mode="valid")


def confounded_action_noise(
    config: Mapping[str, Any],
    num_series: int,
    num_steps: int,
    action_dim: int,
    *,
    seed: int,
) -> np.ndarray:
    """Fresh draws of the action noise a :class:`c2l_rl.ConfoundingNoise` with this ``config`` adds, stationary.

    Series ``i`` is ``scale * sum_{j<d} c_j u_{t-j} + e_t`` for ``t = 0..num_steps-1`` (one confounder per step
    shared by the action dimensions, or one per dimension, as ``config["shared"]`` says), its ``d - 1``
    pre-series confounders drawn too: what the demonstrations' commanded action adds to the expert's, from a
    generator of its own (an oracle resampler rolls the confounded expert with it:
    :func:`c2l_rl.resample_from_iv`'s ``action_noise``).

    Args:
        config: ``ConfoundingNoise(...).config`` (or the same keys: ``duration``, ``distribution``, ``scale``,
            ``weights``, ``distribution_params``, ``action_noise_scale``, ``action_noise_distribution``,
            ``action_noise_params``, ``standardize``, ``shared``).
        num_series, num_steps, action_dim: the output's shape, each ``>= 1``.

    Keyword Args:
        seed: the generator's seed ``>= 0``.

    Returns:
        a float32 array ``[num_series, num_steps, action_dim]``.

    Examples:
        >>> from c2l_rl import ConfoundingNoise
        >>> config = ConfoundingNoise(3, scale=0.5).config
        >>> x = confounded_action_noise(config, 4000, 6, 2, seed=0)
        >>> x.shape, bool((x[..., 0] == x[..., 1]).all())  # one confounder shared by the action dims
        ((4000, 6, 2), True)
        >>> round(float(x.var()), 1)  # sum_j c_j^2 scale^2 = 3 * 0.25
        0.8
        >>> corr = lambda lag: float(np.corrcoef(x[:, 0, 0], x[:, lag, 0])[0, 1])
        >>> round(corr(1), 1), abs(corr(3)) < 0.05  # 2/3 at lag 1; nothing shared from lag d = 3 on
        (0.7, True)
    """
    if not isinstance(config, Mapping) or "duration" not in config:
        raise ValueError(f"config must be a ConfoundingNoise(...).config mapping, got {config!r}.")
    num_series = check_int("num_series", num_series, minimum=1)
    num_steps = check_int("num_steps", num_steps, minimum=1)
    action_dim = check_int("action_dim", action_dim, minimum=1)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be an int >= 0, got {seed!r}.")
    weights = _tcn_weights(int(config["duration"]), config.get("weights"))
    standardize = bool(config.get("standardize", True))
    rng = np.random.default_rng(seed)
    width = 1 if config.get("shared", True) else action_dim
    u = sample_noise(rng, config.get("distribution", "normal"), (num_series, num_steps + weights.size - 1, width),
                     standardize=standardize, params=config.get("distribution_params")) * float(config.get("scale", 1.0))
    # n_t = sum_j c_j u_{t-j}, with u_t at index t + d - 1 of the series
    windows = np.lib.stride_tricks.sliding_window_view(u, weights.size, axis=1)  # [S, T, m, d], oldest first
    noise = windows @ weights[::-1]  # [S, T, m]
    noise = np.broadcast_to(noise, (num_series, num_steps, action_dim)).copy()
    e_scale = float(config.get("action_noise_scale", 0.0))
    if e_scale > 0:
        noise += e_scale * sample_noise(rng, config.get("action_noise_distribution", "normal"), noise.shape,
                                        standardize=standardize, params=config.get("action_noise_params"))
    return noise.astype(np.float32)


def tcn_autocorrelation(weights: Sequence[float], *, max_lag: int) -> np.ndarray:
    """The autocorrelation ``rho(l) = sum_j c_j c_{j+l} / sum_j c_j^2`` of a k-TCN series, ``l = 0..max_lag``.

    It vanishes for ``l >= d``: confounders ``d`` or more steps apart share nothing.

    Examples:
        >>> tcn_autocorrelation([1.0, 2.0], max_lag=2).tolist()
        [1.0, 0.4, 0.0]
    """
    max_lag = check_int("max_lag", max_lag, minimum=0)
    w = _tcn_weights(len(weights), weights)
    acov = np.array([float(w[: w.size - lag] @ w[lag:]) if lag < w.size else 0.0 for lag in range(max_lag + 1)])
    return acov / acov[0]
