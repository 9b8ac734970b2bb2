"""Small linear-algebra helpers shared by the IV regressions and the moment tests.

Examples:
    >>> import torch
    >>> from c2l_rl.stats.linalg import ridge_solve
    >>> gram = torch.tensor([[2.0, 0.0], [0.0, 4.0]], dtype=torch.float64)
    >>> [round(v, 6) for v in ridge_solve(gram, torch.tensor([[2.0], [4.0]], dtype=torch.float64), 0.0).flatten().tolist()]
    [1.0, 1.0]
"""
from __future__ import annotations

import torch

__all__ = ["check_same_rows", "column_mean", "ridge_solve", "standardised_columns"]


def ridge_solve(gram: torch.Tensor, rhs: torch.Tensor, ridge: float) -> torch.Tensor:
    """``(G + ridge * mean(diag G) * I)^{-1} rhs``, via Cholesky with a pseudo-inverse fallback.

    The ridge is relative to the mean diagonal, so it does not depend on the scale of the features.
    """
    scale = float(torch.diagonal(gram).mean()) if gram.numel() else 1.0
    reg = gram + (ridge * max(scale, 1e-300)) * torch.eye(gram.shape[0], dtype=gram.dtype)
    try:
        return torch.cholesky_solve(rhs, torch.linalg.cholesky(reg))
    except RuntimeError:  # singular even with the ridge (e.g. ridge=0 and collinear columns)
        return torch.linalg.pinv(reg, hermitian=True) @ rhs


def column_mean(x: torch.Tensor) -> torch.Tensor:
    """Column means as one matrix-vector product (the same sums whatever the memory layout of ``x``)."""
    return (x.new_ones(1, x.shape[0]) @ x)[0] / x.shape[0]


def standardised_columns(x: torch.Tensor) -> torch.Tensor:
    """``x`` centred and scaled to unit variance per column; constant columns are dropped."""
    x = x - column_mean(x)
    scale = column_mean(x.pow(2)).sqrt()
    keep = scale > 1e-12
    return x[:, keep] / scale[keep]


def check_same_rows(**matrices: torch.Tensor) -> int:
    """The common row count of finite ``[n, k]`` matrices; a ``ValueError`` naming the first bad one."""
    n = next(iter(matrices.values())).shape[0]
    for name, value in matrices.items():
        if value.ndim != 2 or value.shape[0] != n:
            raise ValueError(f"{name} must be a [n, k] matrix with n = {n} rows; got shape {tuple(value.shape)}.")
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"{name} contains NaN or inf.")
    return n
