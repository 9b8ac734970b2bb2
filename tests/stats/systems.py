"""Fast synthetic demonstration systems for the Stage I tests (numpy, no env overhead).

* :func:`linear_tcn`: the Linear env's system (LQR expert) under k-TCN confounding.
* :func:`mlp_tcn`: a gym-shaped nonlinear system: state dim 20, action dim 6, a random two-layer MLP
  expert squashed by tanh (like the shipped SAC experts), actions clipped at +-1 by the dynamics (the
  commanded action is recorded), nonlinear contracting dynamics, one confounder shared by the action
  dimensions persisting ``d`` steps.
"""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from c2l_rl.envs.linear import LinearSystemEnv
from c2l_rl.noise import sample_noise


def _as_tensordict(obs: np.ndarray, act: np.ndarray, expert: np.ndarray | None = None) -> TensorDict:
    N, T = obs.shape[:2]
    done = torch.zeros(N, T, 1, dtype=torch.bool)
    done[:, -1] = True
    td = TensorDict(
        {
            "observation": torch.tensor(obs, dtype=torch.float32),
            "action": torch.tensor(act, dtype=torch.float32),
            ("next", "done"): done,
            ("collector", "mask"): torch.ones(N, T, dtype=torch.bool),
            ("collector", "traj_ids"): torch.arange(N)[:, None].expand(N, T).clone(),
        },
        batch_size=[N, T],
    )
    if expert is not None:
        td["expert_action"] = torch.tensor(expert, dtype=torch.float32)
    return td


def linear_tcn(num_trajectories, steps, duration, distribution, *, seed, scale=0.5, state_noise=0.1,
               state_noise_distribution="normal", policy=None, system_seed=0, action_cost=20.0):
    """k-TCN demonstrations of the Linear env's system (``[N, T]`` layout).

    ``a_t = pi(s_t) + scale * sum_{j<d} u_{t-j}``, ``s_{t+1} = A s_t + B a_t + e_t``; ``pi`` is the LQR
    expert unless ``policy`` (numpy ``[N, ds] -> [N, da]``) is given. ``system_seed`` draws ``(A, B)`` (and
    so the LQR gain) as ``make_env("Linear", system_seed=...)`` does; 0 is the shipped system. ``action_cost``
    is the LQR's ``R = action_cost I`` (1: fast closed loops, weak long-lag instruments).
    """
    env = LinearSystemEnv(seed=0, system_seed=system_seed, action_cost=action_cost)
    A, B, K = env.A, env.B, env.expert_gain.double().numpy()
    policy = policy or (lambda s: -s @ K.T)
    rng = np.random.default_rng(seed)
    N, T = num_trajectories, steps
    u = scale * sample_noise(rng, distribution, (N, T + duration, 1))
    s = rng.standard_normal((N, A.shape[0]))
    obs, act = np.zeros((N, T, A.shape[0])), np.zeros((N, T, B.shape[1]))
    for t in range(T):
        a = policy(s) + u[:, t : t + duration].sum(1)
        obs[:, t], act[:, t] = s, a
        s = s @ A.T + a @ B.T + state_noise * sample_noise(rng, state_noise_distribution, s.shape)
    return _as_tensordict(obs, act)


def mlp_tcn(num_trajectories, steps, duration, distribution="normal", *, seed, scale=0.4, state_dim=20,
            action_dim=6, hidden=64, state_noise=0.1):
    """Gym-shaped nonlinear k-TCN demonstrations with a random MLP expert (see the module docstring).

    A mechanical system: ``state_dim / 2`` positions ``q`` and velocities ``v``; the clipped action
    accelerates the velocities, ``v' = 0.9 v + 0.1 tanh(M q) + 0.1 B clip(a) + state_noise e``,
    ``q' = 0.98 q + 0.1 v'``.
    The expert ``pi(s) = tanh(W2 relu(W1 s))`` is fixed (weights from a fixed seed); ``seed`` draws the
    initial states, the confounders and the state noise. ``expert_action`` holds the clean ``pi(s_t)``.
    """
    half = state_dim // 2
    sys_rng = np.random.default_rng(12345)
    W1 = sys_rng.standard_normal((state_dim, hidden)) * 2.0 / np.sqrt(state_dim)
    W2 = sys_rng.standard_normal((hidden, action_dim)) * 2.0 / np.sqrt(hidden)
    M = sys_rng.standard_normal((half, half)) / np.sqrt(half)
    B = sys_rng.standard_normal((action_dim, half)) * 1.5 / np.sqrt(action_dim)

    def expert(s):
        return np.tanh(np.maximum(s @ W1, 0.0) @ W2)

    rng = np.random.default_rng(seed)
    N, T = num_trajectories, steps
    u = scale * sample_noise(rng, distribution, (N, T + duration, 1))
    q, v = rng.standard_normal((N, half)), 0.5 * rng.standard_normal((N, half))
    obs = np.zeros((N, T, state_dim))
    act = np.zeros((N, T, action_dim))
    clean = np.zeros((N, T, action_dim))
    for t in range(T):
        s = np.concatenate([q, v], 1)
        pi = expert(s)
        a = pi + u[:, t : t + duration].sum(1)
        obs[:, t], act[:, t], clean[:, t] = s, a, pi
        v = 0.9 * v + 0.1 * np.tanh(q @ M) + 0.1 * np.clip(a, -1.0, 1.0) @ B + state_noise * rng.standard_normal(v.shape)
        q = 0.98 * q + 0.1 * v
    return _as_tensordict(obs, act, clean)
