"""Optimistic Adam: optimistic gradient steps on Adam's update direction.

For a smooth two-player game, simultaneous gradient (or Adam) steps rotate around the
equilibrium and usually spiral away from it; the optimistic step ``2 u_t - u_{t-1}``
(Popov's extra-gradient from the past, Daskalakis et al. 2018, "Training GANs with
Optimism") adds the negative feedback that makes the iterates converge. C2L* and
ResiduIL train the policy and the instrument adversary with it.
"""
from __future__ import annotations

import math
from typing import Callable, Iterable

import torch
from torch.optim import Optimizer

__all__ = ["OptimisticAdam"]


class OptimisticAdam(Optimizer):
    r"""Adam whose parameter step is optimistic: ``theta -= lr * (2 u_t - u_{t-1})``.

    ``u_t = m_hat_t / (sqrt(v_hat_t) + eps)`` is Adam's bias-corrected update direction
    and ``u_{t-1}`` the previous one (zero before the first step). With ``betas=(0, b2)``
    and small ``b2``, as Swamy et al. (2022) use for ResiduIL (``lr=5e-5``,
    ``betas=(0, 0.01)``), ``u_t`` is close to a per-coordinate normalised gradient.

    Args:
        params: parameters or parameter groups (dicts may override every option below).
        lr: step size. Defaults to 1e-3.
        betas: Adam's ``(beta1, beta2)``, each in ``[0, 1)``. Defaults to ``(0.0, 0.999)``:
            no first-moment momentum, because momentum (``beta1 = 0.9``) delays the update
            direction and cancels the optimistic correction (on the bilinear game it then
            spirals out like plain Adam); ``beta2`` close to 1 makes ``u_t`` proportional to
            the gradient near the equilibrium, so the iterates converge to it, whereas a small
            ``beta2`` normalises every step to about ``lr`` and leaves an ``O(lr)`` orbit.
        eps: added to ``sqrt(v_hat)``. Defaults to 1e-8.

    Keyword Args:
        weight_decay: weight-decay coefficient. Defaults to 0.
        decoupled_weight_decay: ``True`` shrinks the weights directly
            (``theta *= 1 - lr * weight_decay``, AdamW style); ``False`` (default) adds
            ``weight_decay * theta`` to the gradient (L2 regularisation, Adam style).
        maximize: ascend instead of descend (the adversary of a min-max game).

    Examples:
        >>> import torch
        >>> from c2l_rl import OptimisticAdam
        >>> x = torch.nn.Parameter(torch.ones(()))   # minimises x * y
        >>> y = torch.nn.Parameter(torch.ones(()))   # maximises x * y
        >>> opt = OptimisticAdam([{"params": [x]}, {"params": [y], "maximize": True}], lr=0.05)
        >>> for _ in range(1000):
        ...     opt.zero_grad()
        ...     (x * y).backward()
        ...     opt.step()
        >>> bool(x.abs() < 1e-2 and y.abs() < 1e-2)
        True
    """

    def __init__(
        self,
        params: Iterable,
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.0, 0.999),
        eps: float = 1e-8,
        *,
        weight_decay: float = 0.0,
        decoupled_weight_decay: bool = False,
        maximize: bool = False,
    ):
        _check_options(lr, betas, eps, weight_decay)
        defaults = dict(
            lr=lr,
            betas=tuple(betas),
            eps=eps,
            weight_decay=weight_decay,
            decoupled_weight_decay=bool(decoupled_weight_decay),
            maximize=bool(maximize),
        )
        super().__init__(params, defaults)
        for group in self.param_groups:
            _check_options(group["lr"], group["betas"], group["eps"], group["weight_decay"])

    @torch.no_grad()
    def step(self, closure: Callable[[], torch.Tensor] | None = None):
        """Performs one optimistic step.

        Args:
            closure: optional callable that re-evaluates the model and returns the loss.

        Returns:
            the closure's loss, or ``None``.
        """
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            lr, eps, wd = group["lr"], group["eps"], group["weight_decay"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                grad = p.grad
                if grad.is_sparse:
                    raise RuntimeError("OptimisticAdam does not support sparse gradients.")
                if group["maximize"]:
                    grad = -grad
                if wd != 0 and not group["decoupled_weight_decay"]:
                    grad = grad.add(p, alpha=wd)
                state = self.state[p]
                if len(state) == 0:
                    state["step"] = torch.zeros((), dtype=torch.float32)
                    state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    state["prev_update"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["step"] += 1
                t = float(state["step"])
                exp_avg, exp_avg_sq, prev = state["exp_avg"], state["exp_avg_sq"], state["prev_update"]
                exp_avg.lerp_(grad, 1 - beta1)
                exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
                bias1 = 1 - beta1**t
                bias2_sqrt = math.sqrt(1 - beta2**t)
                update = (exp_avg / bias1) / (exp_avg_sq.sqrt() / bias2_sqrt + eps)
                if wd != 0 and group["decoupled_weight_decay"]:
                    p.mul_(1 - lr * wd)
                # theta -= lr * (2 u_t - u_{t-1}), without allocating the combination.
                p.add_(update, alpha=-2 * lr).add_(prev, alpha=lr)
                prev.copy_(update)
        return loss


def _check_options(lr, betas, eps, weight_decay) -> None:
    if not (isinstance(lr, (int, float)) and math.isfinite(lr) and lr >= 0):
        raise ValueError(f"OptimisticAdam: lr must be a finite number >= 0, got {lr!r}.")
    if len(betas) != 2 or not all(0.0 <= b < 1.0 for b in betas):
        raise ValueError(f"OptimisticAdam: betas must be two numbers in [0, 1), got {betas!r}.")
    if not eps > 0:
        raise ValueError(f"OptimisticAdam: eps must be > 0, got {eps!r}.")
    if not weight_decay >= 0:
        raise ValueError(f"OptimisticAdam: weight_decay must be >= 0, got {weight_decay!r}.")
