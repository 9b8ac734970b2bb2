"""Stage II on ground truth: recovering the LQR gain of the Linear env from 3-TCN-confounded demonstrations.

Setting: ``make_env("Linear", system_seed=1)`` (3 states, 2 actions, LQR expert ``a = -K s``),
confounders ``u ~ Laplace`` acting on 3 consecutive actions, ``a_t = -K s_t + u_t + 0.5 u_{t-1}
+ 2 u_{t-2}`` (one scalar shared by both action dimensions), 64 trajectories of 60 steps. The
instrument ``s_{t-k}`` is valid for ``k >= d - 1 = 2`` (what Stage I finds); ``k = 1`` is not.
Every method fits a linear actor; the figure of merit is ``|K_hat - K|_F / |K|_F``.

Measured over data seeds 0-9 with this file's recipe (``python tests/objectives/test_ground_truth.py``,
about 8 s per seed on one thread) the relative errors are BC 0.31-0.43, ResiduIL 0.65-0.80 x BC,
DoubIL 0.65-0.81 x BC, C2L* 0.06-0.28 x BC and C2L 0.10-0.26 x BC (seed 0, tested here:
BC 0.341, ResiduIL 0.273, DoubIL 0.274, C2L* 0.096, C2L 0.085).

On the default system (``system_seed=0``) C2L's ``k``-step rollouts of the BC policy carry a
structural bias: beyond one step, BC's actions are not the conditional law of the demonstrated
actions given ``s_{t-k}`` (the persisting confounders are missing), so the simulated
``P(s_t | s_{t-k})`` is off. Closed-form population values (1000 trajectories, equal weights,
scale 0.05) put C2L's error at 0.35-0.4 x BC there, and 0.5-0.8 x BC with other confounder
weights, while the minimax IV estimate (C2L*) has no such bias. That is why this test uses
``system_seed=1`` (a slower closed loop, where the BC rollouts nearly reproduce the two-step
law: C2L's population error is 0.07 x BC) to show C2L recovering the gain.
"""
from __future__ import annotations

import time

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.objectives import BCLoss

from c2l_rl import IVFinder, MinimaxIVLoss, OptimisticAdam, ResamplingIVLoss, make_env, resample_from_iv
from c2l_rl.data.demonstrations import collect_demonstrations

ENV_KWARGS = dict(system_seed=1)
CONFOUNDING = dict(duration=3, distribution="laplace", scale=0.2, weights=(1.0, 0.5, 2.0))
NUM_TRAJECTORIES, HORIZON = 64, 60
VALID_LAG = CONFOUNDING["duration"] - 1


def demonstrations(seed: int):
    expert = make_env("Linear", **ENV_KWARGS).base_env.expert_policy()
    env = make_env("Linear", batch_size=[NUM_TRAJECTORIES], max_steps=HORIZON, **ENV_KWARGS)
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


def run_methods(seed: int, *, num_samples: int = 4) -> tuple[dict[str, float], dict[str, float]]:
    """Relative gain errors of BC, ResiduIL, C2L*, DoubIL and C2L on one dataset, and their wall times."""
    data, gain = demonstrations(seed)
    errors, seconds = {}, {}
    start = time.perf_counter()
    bc = linear_actor()
    solve(BCLoss(bc, loss_function="l2"), bc.parameters(), data)  # torchrl's BC, masked by ("collector", "mask")
    errors["BC"], seconds["BC"] = gain_error(bc, gain), time.perf_counter() - start
    rollout_env = make_env("Linear", batch_size=[2048], **ENV_KWARGS)
    for name, lag in (("ResiduIL", 1), ("C2L*", VALID_LAG)):
        start = time.perf_counter()
        annotated = IVFinder(lag=lag)(data.clone())
        actor, discriminator = linear_actor(), nn.Linear(3, 2)
        play(MinimaxIVLoss(actor, discriminator, discriminator_penalty=0.0), actor, discriminator, annotated)
        errors[name], seconds[name] = gain_error(actor, gain), time.perf_counter() - start
    for name, lag in (("DoubIL", 1), ("C2L", VALID_LAG)):
        start = time.perf_counter()
        annotated = IVFinder(lag=lag)(data.clone())
        annotated = resample_from_iv(rollout_env, bc, annotated, lag, num_samples=num_samples, seed=seed)
        actor = linear_actor()
        solve(ResamplingIVLoss(actor, double_sample=True), actor.parameters(), annotated)
        errors[name], seconds[name] = gain_error(actor, gain), time.perf_counter() - start
    return errors, seconds


@pytest.mark.filterwarnings("ignore:The name target_actor_network_params")  # torchrl's BCLoss
def test_iv_methods_with_the_valid_lag_recover_the_lqr_gain_and_lag_one_baselines_do_not():
    errors, _ = run_methods(seed=0)
    bc = errors["BC"]
    assert bc > 0.25, errors  # confounding biases behavioural cloning (measured 0.34)
    # with the valid instrument s_{t-2}, both C2L variants cut BC's error by at least half
    assert errors["C2L*"] <= 0.5 * bc, errors
    assert errors["C2L"] <= 0.5 * bc, errors
    # with the invalid instrument s_{t-1} (lag 1: ResiduIL, DoubIL) the bias stays
    for name in ("ResiduIL", "DoubIL"):
        assert errors[name] >= 0.5 * bc, errors
        assert errors[name] >= 1.5 * max(errors["C2L*"], errors["C2L"]), errors


if __name__ == "__main__":  # the figures quoted in the module docstring
    torch.set_num_threads(1)
    for seed in range(10):
        errs, secs = run_methods(seed)
        ratios = {k: round(v / errs["BC"], 2) for k, v in errs.items() if k != "BC"}
        print(seed, {k: round(v, 3) for k, v in errs.items()}, "x BC:", ratios,
              "seconds:", {k: round(v, 1) for k, v in secs.items()}, flush=True)
