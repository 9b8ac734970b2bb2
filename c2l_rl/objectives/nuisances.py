"""DML-IL's cross-fitted first stage: each trajectory's fold (:func:`assign_folds`) and the frozen nuisances.

:class:`DMLNuisances` holds, for each of ``F`` folds, the mixture density ``F(h | z)`` and the outcome model
``g(z) = E[a | z]`` fitted on the other folds (:func:`c2l_rl.training.dml.fit_dml_nuisances`), and answers
each row from its own fold; :class:`~c2l_rl.objectives.dml.DMLIVLoss` trains the policy on them.
"""
from __future__ import annotations

import torch
from torch import nn

from c2l_rl.episodes import episode_folds
from c2l_rl.policies.folded import FoldedMixtureDensity, FoldedMLP, sample_mixture
from c2l_rl.validation import check_int, check_seed

__all__ = ["DMLNuisances", "assign_folds"]


def assign_folds(num_trajectories: int, folds: int, *, seed: int) -> torch.Tensor:
    """A balanced random fold ``0..folds-1`` per trajectory (``[N]`` int64), a pure function of ``seed``.

    Fold sizes differ by at most one trajectory: :func:`c2l_rl.episodes.episode_folds`, with the arguments
    checked (integers, a seed that is not ``None``) and DML's error for too few trajectories.

    Raises:
        ValueError: for ``folds < 2`` or fewer trajectories than folds.

    Examples:
        >>> assign_folds(7, 3, seed=0).bincount().tolist()
        [3, 2, 2]
    """
    folds = check_int("folds", folds, minimum=2)
    num_trajectories = check_int("num_trajectories", num_trajectories, minimum=1)
    seed = check_seed(seed, allow_none=False)
    if num_trajectories < folds:
        raise ValueError(
            f"Cross-fitting with {folds} folds needs at least {folds} trajectories (each fold holds whole "
            f"trajectories); got {num_trajectories}. Collect more trajectories or use fewer folds."
        )
    return episode_folds(num_trajectories, folds, seed=seed)


class DMLNuisances(nn.Module):
    """The frozen, cross-fitted first stage of DML-IV: ``F(h | z)`` and ``E[a | z]`` for each of ``F`` folds.

    Built by :func:`c2l_rl.training.dml.fit_dml_nuisances` (or :func:`~c2l_rl.training.dml.fit_fold_nuisances`).
    Inputs are standardised with each fold's own training statistics, so fold ``j`` depends on nothing
    from its own trajectories.

    Args:
        density: a :class:`~c2l_rl.policies.folded.FoldedMixtureDensity` of the standardised history given
            the standardised instrument.
        outcome: a :class:`~c2l_rl.policies.folded.FoldedMLP` of the standardised action given the standardised
            instrument.

    Keyword Args:
        lag: the instrument lag ``k`` the nuisances were fitted for.
        history: ``H``, the number of observations in a history window.
        stats: per-fold ``(mean, std)`` of ``z``, ``h`` and ``a``: a dict with keys ``z_mean``, ``z_std``,
            ``h_mean``, ``h_std``, ``a_mean``, ``a_std``, each ``[F, dim]``.
        diagnostics: optional dict of floats (out-of-fold fit quality), kept as :attr:`diagnostics`.
    """

    def __init__(self, density: FoldedMixtureDensity, outcome: FoldedMLP, *, lag: int, history: int,
                 stats: dict[str, torch.Tensor], diagnostics: dict[str, float] | None = None):
        super().__init__()
        self.density = density
        self.outcome_model = outcome
        self.lag = check_int("lag", lag, minimum=1)
        self.history = check_int("history", history, minimum=1)
        for name in ("z_mean", "z_std", "h_mean", "h_std", "a_mean", "a_std"):
            self.register_buffer(name, stats[name].to(torch.float32).clone())
        self.diagnostics = dict(diagnostics or {})
        for p in self.parameters():
            p.requires_grad_(False)
        self.eval()

    @property
    def folds(self) -> int:
        return int(self.z_mean.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.z_mean.shape[1])

    @property
    def history_dim(self) -> int:
        return int(self.h_mean.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.a_mean.shape[1])

    def _check(self, z: torch.Tensor, fold: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if z.ndim != 2 or z.shape[1] != self.obs_dim:
            raise ValueError(f"z must be [B, {self.obs_dim}] instruments; got shape {tuple(z.shape)}.")
        fold = torch.as_tensor(fold)
        if fold.dtype.is_floating_point or fold.dtype == torch.bool or fold.shape != z.shape[:1]:
            raise ValueError(f"fold must be an integer tensor of shape [{z.shape[0]}]; got {fold.dtype} {tuple(fold.shape)}.")
        fold = fold.long()
        if fold.numel() and (int(fold.min()) < 0 or int(fold.max()) >= self.folds):
            raise ValueError(f"fold ids must lie in 0..{self.folds - 1}; got {int(fold.min())}..{int(fold.max())}.")
        return z.to(self.z_mean.dtype), fold

    def _grouped(self, z: torch.Tensor, fold: torch.Tensor):
        """Rows arranged as ``[F, C, ds]`` (each fold's rows, padded), with the map back to ``[B]``."""
        counts = torch.bincount(fold, minlength=self.folds)
        order = torch.argsort(fold, stable=True)
        sorted_fold = fold[order]
        pos = torch.arange(fold.numel()) - (torch.cumsum(counts, 0) - counts)[sorted_fold]
        width = max(int(counts.max()) if fold.numel() else 0, 1)
        x = torch.zeros(self.folds, width, self.obs_dim, dtype=z.dtype)
        x[sorted_fold, pos] = (z[order] - self.z_mean[sorted_fold]) / self.z_std[sorted_fold]
        return x, order, sorted_fold, pos

    @torch.no_grad()
    def outcome(self, z: torch.Tensor, fold: torch.Tensor) -> torch.Tensor:
        """``g_fold(z) = E^[a | z]`` from each row's own fold, ``[B, da]``."""
        z, fold = self._check(z, fold)
        x, order, f, pos = self._grouped(z, fold)
        out = torch.empty(z.shape[0], self.action_dim, dtype=z.dtype)
        out[order] = self.outcome_model(x)[f, pos] * self.a_std[f] + self.a_mean[f]
        return out

    @torch.no_grad()
    def mixture(self, z: torch.Tensor, fold: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Each row's fitted ``F_fold(h | z)`` in data units: ``(weights [B, K], mean [B, K, D], std [B, K, D])``."""
        z, fold = self._check(z, fold)
        x, order, f, pos = self._grouped(z, fold)
        logits, mean, log_std = self.density(x)
        k, d = self.density.components, self.history_dim
        w = torch.empty(z.shape[0], k, dtype=z.dtype)
        mu = torch.empty(z.shape[0], k, d, dtype=z.dtype)
        sd = torch.empty(z.shape[0], k, d, dtype=z.dtype)
        w[order] = torch.softmax(logits[f, pos], -1)
        mu[order] = mean[f, pos] * self.h_std[f].unsqueeze(-2) + self.h_mean[f].unsqueeze(-2)
        sd[order] = torch.exp(log_std[f, pos]) * self.h_std[f].unsqueeze(-2)
        return w, mu, sd

    @torch.no_grad()
    def standardized_log_prob(self, z: torch.Tensor, histories: torch.Tensor, fold: torch.Tensor) -> torch.Tensor:
        """``log F_fold(h | z)`` per row, ``[B]``, of the history standardised with the fold's statistics."""
        z, fold = self._check(z, fold)
        if histories.shape != (z.shape[0], self.history_dim):
            raise ValueError(f"histories must be [{z.shape[0]}, {self.history_dim}]; got {tuple(histories.shape)}.")
        x, order, f, pos = self._grouped(z, fold)
        y = torch.zeros(self.folds, x.shape[1], self.history_dim, dtype=x.dtype)
        y[f, pos] = (histories[order].to(x.dtype) - self.h_mean[f]) / self.h_std[f]
        out = torch.empty(z.shape[0], dtype=x.dtype)
        out[order] = self.density.log_prob(x, y)[f, pos]
        return out

    @torch.no_grad()
    def sample_histories(self, z: torch.Tensor, fold: torch.Tensor, num_samples: int, *,
                         generator: torch.Generator | None = None) -> torch.Tensor:
        """``num_samples`` histories per row from its fold's ``F(h | z)``: ``[B, M, D]`` in data units."""
        num_samples = check_int("num_samples", num_samples, minimum=1)
        w, mu, sd = self.mixture(z, fold)
        return sample_mixture(torch.log(w.clamp_min(1e-30)), mu, sd, num_samples, generator=generator)

