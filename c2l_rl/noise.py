"""Standardised noise distributions shared by the confounders and the ``Linear`` env.

Every distribution is centred and scaled to mean 0 and variance 1 (when
``standardize=True``), so that ``scale`` alone sets the noise level and the
*shape* of the distribution (skew, tails) is what changes between settings.
Non-Gaussian shapes are what make Stage I possible in linear systems.

Examples:
    >>> import numpy as np
    >>> from c2l_rl.noise import sample_noise
    >>> x = sample_noise(np.random.default_rng(0), "laplace", (100_000,))
    >>> bool(abs(x.mean()) < 0.02 and abs(x.var() - 1) < 0.03)
    True
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

__all__ = ["DISTRIBUTIONS", "DEFAULT_SHAPE_PARAMS", "sample_noise", "validate_distribution"]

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


_SAMPLERS: dict[str, Callable] = {
    "normal": _normal,
    "uniform": _uniform,
    "gamma": _gamma,
    "exponential": _exponential,
    "lognormal": _lognormal,
    "beta": _beta,
    "laplace": _laplace,
    "student_t": _student_t,
}


def validate_distribution(distribution: str, params: dict | None = None) -> dict[str, float]:
    """Checks a distribution name and returns its full shape-parameter dict.

    Raises:
        ValueError: for an unknown name or unknown shape parameters.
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
    size,
    *,
    standardize: bool = True,
    params: dict | None = None,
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
    """
    full = validate_distribution(distribution, params)
    x, mean, std = _SAMPLERS[distribution](rng, size, full)
    x = np.asarray(x, dtype=np.float64)
    if standardize:
        x = (x - mean) / std
    return x
