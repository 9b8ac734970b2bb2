"""Stage II on ground truth: recovering the LQR gain of Linear systems from 3-TCN-confounded demonstrations.

Setting: ``make_env("Linear", system_seed=s)`` (3 states, 2 actions, LQR expert ``a = -K s``),
confounders ``u ~ Laplace`` acting on 3 consecutive actions, ``a_t = -K s_t + u_t + 0.5 u_{t-1}
+ 2 u_{t-2}`` (one scalar shared by both action dimensions), 64 trajectories of 60 steps. The
instrument ``s_{t-k}`` is valid for ``k >= d - 1 = 2`` (what Stage I finds); ``k = 1`` is not.
Every method fits a linear actor; the figure of merit is ``|K_hat - K|_F / |K|_F``.

The test runs the first four systems (``system_seed`` 0-3, not chosen for the outcome) with full-batch
solvers. The same comparison with the main job's own settings, on 10 systems and two dataset sizes, is
``benchmarks/bench_linear_systems.py``; its tables are in RESULTS.md.
"""
from __future__ import annotations

import warnings

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.objectives import BCLoss

from c2l_rl import (
    IVFinder,
    MinimaxIVLoss,
    OptimisticAdam,
    ResamplingIVLoss,
    collect_demonstrations,
    make_env,
    resample_from_iv,
)

CONFOUNDING = dict(duration=3, distribution="laplace", scale=0.2, weights=(1.0, 0.5, 2.0))
NUM_TRAJECTORIES, HORIZON = 64, 60
VALID_LAG = CONFOUNDING["duration"] - 1
TESTED_SYSTEMS = (0, 1, 2, 3)


def demonstrations(system_seed: int, seed: int = 0):
    expert = make_env("Linear", system_seed=system_seed).base_env.expert_policy()
    env = make_env("Linear", batch_size=[NUM_TRAJECTORIES], max_steps=HORIZON, system_seed=system_seed)
    data = collect_demonstrations(env, expert, NUM_TRAJECTORIES, max_steps=HORIZON, seed=seed,
                                  frames_per_batch=NUM_TRAJECTORIES * HORIZON, confounding=CONFOUNDING)
    return data, expert.module.gain


def linear_actor() -> TensorDictModule:
    torch.manual_seed(0)
    return TensorDictModule(nn.Linear(3, 2), in_keys=["observation"], out_keys=["action"])


def solve(loss, params, data) -> None:
    """Full-batch L-BFGS: BC and the resampling losses are quadratic in a linear actor."""
    opt = torch.optim.LBFGS(params, max_iter=100, tolerance_grad=1e-9, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        value = loss(data)["loss_actor" if "loss_actor" in loss.out_keys else "loss_bc"]
        value.backward()
        return value

    opt.step(closure)


def play(loss, actor, discriminator, data, *, steps=500, lr=3e-2) -> None:
    """Simultaneous optimistic steps of both players, full batch, linearly decaying step size."""
    opt = OptimisticAdam([{"params": list(actor.parameters())}, {"params": list(discriminator.parameters())}],
                         lr=lr, betas=(0.0, 0.99))
    schedule = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 1 - i / steps)
    for _ in range(steps):
        out = loss(data)
        opt.zero_grad()
        (out["loss_actor"] + out["loss_discriminator"]).backward()
        opt.step()
        schedule.step()


def gain_error(actor, gain) -> float:
    return float((-actor.module.weight.detach() - gain).norm() / gain.norm())


def run_methods(system_seed: int, *, num_samples: int = 4):
    """Relative gain errors of BC, ResiduIL, C2L*, DoubIL and C2L on one system."""
    data, gain = demonstrations(system_seed)
    errors = {}
    bc = linear_actor()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="The name target_actor_network_params")  # torchrl's BCLoss
        bc_loss = BCLoss(bc, loss_function="l2")
    solve(bc_loss, bc.parameters(), data)  # masked by ("collector", "mask")
    errors["BC"] = gain_error(bc, gain)
    for name, lag in (("ResiduIL", 1), ("C2L*", VALID_LAG)):
        annotated = IVFinder(lag=lag)(data.clone())
        actor, discriminator = linear_actor(), nn.Linear(3, 2)
        play(MinimaxIVLoss(actor, discriminator, discriminator_penalty=0.0), actor, discriminator, annotated)
        errors[name] = gain_error(actor, gain)
    rollout_env = make_env("Linear", batch_size=[4096], system_seed=system_seed)
    for name, lag in (("DoubIL", 1), ("C2L", VALID_LAG)):
        annotated = IVFinder(lag=lag)(data.clone())
        annotated = resample_from_iv(rollout_env, bc, annotated, num_samples=num_samples, seed=0,
                                     action_model="residual_blocks")
        actor = linear_actor()
        solve(ResamplingIVLoss(actor, double_sample=True), actor.parameters(), annotated)
        errors[name] = gain_error(actor, gain)
    return errors


@pytest.fixture(scope="module")
def errors_per_system():
    return {s: run_methods(s) for s in TESTED_SYSTEMS}


@pytest.mark.slow
def test_iv_methods_with_the_valid_lag_recover_the_lqr_gain_on_every_system(errors_per_system):
    ratios = {"C2L*": [], "C2L": []}
    for system, errors in errors_per_system.items():
        bc = errors["BC"]
        assert bc > 0.2, (system, errors)  # confounding biases behavioural cloning (measured 0.28-0.61)
        for name in ratios:
            ratios[name].append(errors[name] / bc)
            assert errors[name] <= 0.75 * bc, (system, errors)  # measured <= 0.65 x BC
        # C2L's resampled law is right: it tracks the minimax IV estimate
        assert errors["C2L"] <= 1.5 * errors["C2L*"] + 0.02, (system, errors)
    for name, values in ratios.items():
        assert sum(values) / len(values) <= 0.5, ratios  # measured mean 0.39 (C2L*), 0.43 (C2L)


@pytest.mark.slow
def test_lag_one_baselines_keep_the_confounding_bias_on_every_system(errors_per_system):
    for system, errors in errors_per_system.items():
        for name in ("ResiduIL", "DoubIL"):  # s_{t-1} is not a valid instrument for d = 3
            assert errors[name] >= 0.7 * errors["BC"], (system, errors)
            assert errors[name] >= 1.5 * max(errors["C2L*"], errors["C2L"]), (system, errors)

