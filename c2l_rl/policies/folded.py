"""``F`` independent networks run as one batched model (``[F, B, in] -> [F, B, out]``): MLPs, mixture densities.

One network per fold of DML-IL's cross-fitted nuisances (:mod:`c2l_rl.objectives.nuisances`), per member of a
BC ensemble, or a single one (``F = 1``); :func:`sample_mixture` draws from a mixture density's output.

Examples:
    >>> from c2l_rl.policies.folded import FoldedMLP
    >>> net = FoldedMLP(3, 2, 1, [8], generator=torch.Generator().manual_seed(0))
    >>> net(torch.randn(3, 5, 2)).shape  # one network per fold, applied to its own batch
    torch.Size([3, 5, 1])
"""
from __future__ import annotations

import math

import torch
from torch import nn

from c2l_rl.policies.networks import ACTIVATIONS
from c2l_rl.validation import check_int

__all__ = ["FoldedMLP", "FoldedMixtureDensity", "sample_mixture"]

_LOG_STD_MIN, _LOG_STD_MAX = -5.0, 3.0  # in standardised units; the floor keeps exact (H > k) parts finite


class FoldedMLP(nn.Module):
    """``F`` independent MLPs evaluated together: ``[F, B, in] -> [F, B, out]`` by batched matmuls.

    Each fold's weights only ever touch its own slice of the input, so training the sum of the folds'
    losses with an elementwise optimiser (Adam/AdamW) trains each fold exactly as if it were alone.

    Args:
        folds: ``F >= 1``.
        in_dim, out_dim: input and output sizes.
        hidden_sizes: widths of the hidden layers (``[]`` = affine).
        activation: ``"relu"``, ``"tanh"`` or ``"elu"``.

    Keyword Args:
        generator: seeds the initialisation (``nn.Linear``'s uniform scheme, per fold).
    """

    def __init__(self, folds: int, in_dim: int, out_dim: int, hidden_sizes=(), activation: str = "relu", *,
                 generator: torch.Generator | None = None):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}; got {activation!r}.")
        sizes = [check_int("in_dim", in_dim, minimum=1), *[check_int("hidden size", h, minimum=1)
                                                          for h in hidden_sizes], check_int("out_dim", out_dim, minimum=1)]
        self.folds = check_int("folds", folds, minimum=1)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter((torch.rand(folds, fan_in, fan_out, generator=generator) * 2 - 1) * bound))
            self.biases.append(nn.Parameter((torch.rand(folds, 1, fan_out, generator=generator) * 2 - 1) * bound))
        self.activation = ACTIVATIONS[activation]()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = self.activation(x)
        return x


class FoldedMixtureDensity(nn.Module):
    """``F`` mixture-density networks ``p(y | x) = sum_c w_c(x) N(y; mu_c(x), diag sigma_c(x)^2)``.

    Args:
        folds, in_dim, out_dim: ``F``, the size of ``x`` and of ``y``.
        components: ``K_mix >= 1`` Gaussian components.
        hidden_sizes, activation: the trunk (see :class:`FoldedMLP`).

    Keyword Args:
        generator: seeds the initialisation.
    """

    def __init__(self, folds: int, in_dim: int, out_dim: int, components: int, hidden_sizes=(),
                 activation: str = "relu", *, generator: torch.Generator | None = None):
        super().__init__()
        self.components = check_int("mixture_components", components, minimum=1)
        self.out_dim = check_int("out_dim", out_dim, minimum=1)
        self.net = FoldedMLP(folds, in_dim, components * (1 + 2 * out_dim), hidden_sizes, activation,
                             generator=generator)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(logits [..., K], mean [..., K, D], log_std [..., K, D])`` for ``x`` of shape ``[F, B, in]``."""
        out = self.net(x)
        k, d = self.components, self.out_dim
        logits = out[..., :k]
        mean = out[..., k: k + k * d].unflatten(-1, (k, d))
        log_std = out[..., k + k * d:].unflatten(-1, (k, d)).clamp(_LOG_STD_MIN, _LOG_STD_MAX)
        return logits, mean, log_std

    def log_prob(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``log p(y | x)``, ``[F, B]``, for ``x`` ``[F, B, in]`` and ``y`` ``[F, B, D]``."""
        logits, mean, log_std = self(x)
        z = (y.unsqueeze(-2) - mean) * torch.exp(-log_std)
        comp = -0.5 * z.pow(2).sum(-1) - log_std.sum(-1) - 0.5 * self.out_dim * math.log(2 * math.pi)
        return torch.logsumexp(torch.log_softmax(logits, -1) + comp, -1)


def sample_mixture(logits: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, num_samples: int, *,
                   generator: torch.Generator | None = None) -> torch.Tensor:
    """``num_samples`` draws per row of a diagonal Gaussian mixture: ONE component, then a draw from it.

    Args:
        logits: ``[B, K]`` component logits.
        mean, std: ``[B, K, D]``.

    Returns:
        ``[B, num_samples, D]``. (A weighted sum of every component's draw, as DML-IL's released sampler
        returns, is not a draw of the mixture: for two separated modes it lands between them.)
    """
    probs = torch.softmax(logits, -1)
    comp = torch.multinomial(probs, num_samples, replacement=True, generator=generator)  # [B, M]
    index = comp.unsqueeze(-1).expand(-1, -1, mean.shape[-1])
    eps = torch.randn(index.shape, generator=generator, dtype=mean.dtype, device=mean.device)
    return torch.gather(mean, 1, index) + torch.gather(std, 1, index) * eps

