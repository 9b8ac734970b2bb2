"""Tests of ConfoundingNoise, following TorchRL's transform checklist.

single env (check_env_specs, rollout in both modes), compose, serial/parallel
inside (clear error) and outside (works, batched history, partial resets),
collectors, replay buffer round trip, offline (no env) use; plus the recorded
identities and a statistical check of the noise process.
"""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from c2l_rl import ConfoundingNoise, make_env
from c2l_rl.envs.linear import LinearSystemEnv
from c2l_rl.noise import DISTRIBUTIONS

RECORDED = ("action", "executed_action", "expert_action", "confounder", "confounding_noise", "confounder_history")


def confounded(env, **kwargs):
    kwargs.setdefault("seed", 0)
    duration = kwargs.pop("duration", 2)
    return TransformedEnv(env, ConfoundingNoise(duration, **kwargs), auto_unwrap=False)


def linear_factory(max_steps, seed):
    def make():
        return make_env("Linear", seed=seed, max_steps=max_steps)

    return make


_EXPERT = LinearSystemEnv().expert_policy()


def expert():
    return _EXPERT


class BoundedLinearEnv(LinearSystemEnv):
    """The Linear env with actions bounded to [-0.3, 0.3] (it executes whatever it receives)."""

    def _make_specs(self):
        super()._make_specs()
        self.action_spec = Bounded(low=-0.3, high=0.3, shape=(*self.batch_size, self.action_dim),
                                   dtype=torch.float32)


def assert_recorded_identities(td, cn: ConfoundingNoise, *, low=None, high=None):
    """The relations every recorded step must satisfy."""
    for key in RECORDED:
        assert key in td.keys(), key
    noise, history = td["confounding_noise"], td["confounder_history"]
    torch.testing.assert_close(td["action"] - td["expert_action"], noise, rtol=0, atol=1e-6)
    executed = td["action"] if low is None else td["action"].clamp(low, high)
    assert torch.equal(td["executed_action"], executed)
    assert torch.equal(td["confounder"], history[..., 0, :])
    if cn.action_noise_scale == 0:
        weights = torch.tensor(cn.weights, dtype=torch.float32).view(-1, 1)
        expected = (history * weights).sum(-2).expand_as(noise)
        torch.testing.assert_close(noise, expected, rtol=0, atol=1e-6)


# ------------------------------------------------------------------ arguments
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(duration=0), "duration"),
        (dict(duration=2.5), "duration"),
        (dict(duration=True), "duration"),
        (dict(distribution="cauchy"), "Unknown distribution"),
        (dict(scale=-1.0), "scale"),
        (dict(scale=float("nan")), "scale"),
        (dict(scale=float("inf")), "scale"),
        (dict(duration=3, weights=[1.0, 1.0]), "length duration=3"),
        (dict(weights=[1.0, float("nan")]), "finite"),
        (dict(action_noise_scale=-0.1), "action_noise_scale"),
        (dict(action_noise_distribution="foo"), "Unknown distribution"),
        (dict(distribution_params={"df": 3}), "no parameter"),
        (dict(seed=-1), "seed"),
    ],
)
def test_invalid_arguments_raise_value_error(kwargs, match):
    duration = kwargs.pop("duration", 2)
    with pytest.raises(ValueError, match=match):
        ConfoundingNoise(duration, **kwargs)


# ------------------------------------------------------------------ single env
def test_check_env_specs_single_env():
    env = confounded(make_env("Linear", seed=0), duration=3)
    check_env_specs(env, break_when_any_done="both")
    assert env.observation_spec["confounder_history"].shape == (3, 1)
    assert "confounder_history" in env.state_spec.keys()  # the transform's env state


@pytest.mark.parametrize("break_when_any_done", [True, False])
def test_rollout_records_keys_at_root(break_when_any_done):
    cn = ConfoundingNoise(3, weights=[1.0, -0.5, 2.0], distribution="gamma", scale=0.7, seed=3)
    env = TransformedEnv(make_env("Linear", seed=0, max_steps=30), cn, auto_unwrap=False)
    td = env.rollout(40, expert(), break_when_any_done=break_when_any_done)
    assert td.shape == ((30,) if break_when_any_done else (40,))
    assert_recorded_identities(td, cn)
    # expert_action is the clean policy applied to the recorded state
    torch.testing.assert_close(td["expert_action"], expert()(td.select("observation"))["action"])
    # the history shifts by one each step inside an episode
    ep = td[:30]
    assert torch.equal(ep["confounder_history"][1:, 1:], ep["confounder_history"][:-1, :-1])
    assert torch.equal(ep["next", "confounder_history"][:-1], ep["confounder_history"][1:])
    assert (td["confounding_noise"].abs() > 0).all()


def test_env_step_records_and_base_env_executes_clipped_action():
    base = BoundedLinearEnv(noise_scale=0.0, seed=0)
    env = confounded(base, duration=2, scale=0.4, seed=1)
    cn = env.transform
    td = env.reset()
    clipped = 0
    for _ in range(60):
        td = expert()(td)
        policy_action = td["action"].clone()
        td = env.step(td)
        assert torch.equal(td["expert_action"], policy_action)
        assert_recorded_identities(td, cn, low=-0.3, high=0.3)
        clipped += int((td["executed_action"] != td["action"]).sum())
        # the simulator executed the clipped action: s' = A s + B clip(a)
        s = td["observation"].double()
        expected_next = s @ torch.as_tensor(base.A).T + td["executed_action"].double() @ torch.as_tensor(base.B).T
        torch.testing.assert_close(td["next", "observation"].double(), expected_next, rtol=1e-5, atol=1e-5)
        td = td["next"].clone()
    assert 0 < clipped < 120  # some clipping happened, not everywhere


def test_compose_placement_warns_and_records_through_collectors_and_rollout():
    cn = ConfoundingNoise(2, scale=0.5, seed=0)
    env = make_env("Linear", seed=0, max_steps=9)
    with pytest.warns(UserWarning, match="inside a Compose"):
        env.append_transform(cn)
        check_env_specs(env)
    assert isinstance(env.transform, Compose)
    assert_recorded_identities(env.rollout(20, expert()), cn)
    collector = Collector(env, expert(), frames_per_batch=25, total_frames=50, auto_register_policy_transforms=False)
    for batch in collector:
        assert_recorded_identities(batch, cn)
    collector.shutdown()


def test_collector_records_across_episodes():
    cn = ConfoundingNoise(3, distribution="laplace", scale=0.3, seed=5)
    env = TransformedEnv(make_env("Linear", seed=1, max_steps=7), cn, auto_unwrap=False)
    collector = Collector(env, expert(), frames_per_batch=20, total_frames=40, auto_register_policy_transforms=False)
    batches = [b.clone() for b in collector]
    collector.shutdown()
    data = torch.cat(batches, 0)
    assert_recorded_identities(data, cn)
    starts = data["step_count"].squeeze(-1) == 0
    assert int(starts.sum()) == 6  # 40 steps / 7 per episode
    hist = data["confounder_history"]
    within = ~starts[1:]
    # within an episode the history shifts; at an episode start it is fresh
    assert torch.equal(hist[1:][within][:, 1:], hist[:-1][within][:, :-1])
    assert not torch.equal(hist[1:][~within][:, 1:], hist[:-1][~within][:, :-1])


def test_deterministic_for_a_seed():
    def run(seed):
        env = confounded(make_env("Linear", seed=0, max_steps=10), duration=2, seed=seed)
        return env.rollout(25, expert(), break_when_any_done=False)

    a, b, c = run(7), run(7), run(8)
    assert (a == b).all()
    assert not torch.equal(a["confounder"], c["confounder"])
    assert torch.equal(a["sim_state"][0], c["sim_state"][0])  # the env's own seed is untouched


def test_clone_has_its_own_generator():
    cn = ConfoundingNoise(2, seed=5)
    copy_ = cn.clone()
    assert copy_._rng is not cn._rng
    assert torch.equal(copy_._draw_confounders((4,)), cn._draw_confounders((4,)))  # same state, own stream


# ------------------------------------------------------------- batched envs
def test_inside_batched_env_raises_clear_error():
    def inner():
        return confounded(make_env("Linear"), duration=2)

    def inner_compose():
        return make_env("Linear").append_transform(ConfoundingNoise(2))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for factory in (inner, inner_compose):
            with pytest.raises(RuntimeError, match="OUTER env"):
                SerialEnv(2, factory)
        with pytest.raises(RuntimeError, match="OUTER env"):
            ParallelEnv(2, inner)


def test_serial_outer_partial_resets():
    cn = ConfoundingNoise(3, scale=0.5, seed=2)
    factories = [linear_factory(5, 0), linear_factory(8, 1), linear_factory(11, 2)]
    env = TransformedEnv(SerialEnv(3, factories), cn)
    check_env_specs(env)
    td = env.rollout(30, expert(), break_when_any_done=False)
    assert td.shape == (3, 30)
    assert_recorded_identities(td, cn)
    hist = td["confounder_history"]
    starts = td["step_count"].squeeze(-1) == 0
    within = ~starts[:, 1:]
    assert torch.equal(hist[:, 1:][within][:, 1:], hist[:, :-1][within][:, :-1])
    # each row reset on its own schedule
    assert starts[0].nonzero().squeeze(-1).tolist() == [0, 5, 10, 15, 20, 25]
    assert starts[2].nonzero().squeeze(-1).tolist() == [0, 11, 22]

    # a manual partial reset gives a fresh history to the reset row only
    state = env.reset()
    for _ in range(3):
        _, state = env.step_and_maybe_reset(expert()(state))
    before = state["confounder_history"].clone()
    state["done"][0] = True
    after = env.maybe_reset(state)
    assert torch.equal(after["confounder_history"][1:], before[1:])
    assert not torch.equal(after["confounder_history"][0], before[0])


def test_parallel_outer_collector():
    cn = ConfoundingNoise(2, distribution="exponential", scale=0.5, seed=4)
    env = TransformedEnv(ParallelEnv(2, [linear_factory(6, 0), linear_factory(9, 1)], mp_start_method="fork"), cn)
    try:
        collector = Collector(env, expert(), frames_per_batch=40, total_frames=40,
                              auto_register_policy_transforms=False)
        batch = next(iter(collector))
        collector.shutdown()
    finally:
        if not env.is_closed:
            env.close()
    assert batch.shape == (2, 20)
    assert_recorded_identities(batch, cn)
    starts = batch["step_count"].squeeze(-1) == 0
    assert starts[0].nonzero().squeeze(-1).tolist() == [0, 6, 12, 18]
    assert starts[1].nonzero().squeeze(-1).tolist() == [0, 9, 18]


# --------------------------------------------------------------- offline use
def test_replay_buffer_round_trip_keeps_all_keys():
    cn = ConfoundingNoise(3, scale=0.5, seed=0)
    env = TransformedEnv(make_env("Linear", seed=0, max_steps=10), cn, auto_unwrap=False)
    data = env.rollout(30, expert(), break_when_any_done=False)
    data.set(("collector", "traj_ids"), (data["step_count"].squeeze(-1) == 0).cumsum(0) - 1)
    offline = ConfoundingNoise(3)  # the identity offline: nothing is re-drawn
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=12, transform=offline)
    rb.extend(data)
    sample = rb.sample()
    index = sample["index"]
    assert set(data.keys(True, True)) <= set(sample.keys(True, True))
    assert (sample.exclude("index") == data[index]).all()
    assert_recorded_identities(sample, cn)


def test_offline_call_is_identity():
    cn = ConfoundingNoise(2)
    td = TensorDict(action=torch.randn(4, 2), observation=torch.randn(4, 3), batch_size=[4])
    ref = td.clone()
    assert cn(td) is td and (td == ref).all()
    assert (cn.inv(td) == ref).all()


# ------------------------------------------------------- statistical checks
def sample_noise_process(cn: ConfoundingNoise, *, batch: int, steps: int, seed: int = 0):
    base = LinearSystemEnv(noise_scale=0.0, seed=seed, batch_size=[batch])
    env = TransformedEnv(base, cn, auto_unwrap=False)
    td = env.rollout(steps, base.expert_policy(), break_when_any_done=False)
    return td  # [batch, steps]


def expected_autocovariance(cn: ConfoundingNoise, lag: int) -> float:
    c = np.asarray(cn.weights)
    value = cn.scale**2 * float(np.sum(c[: len(c) - lag] * c[lag:])) if lag < len(c) else 0.0
    return value + (cn.action_noise_scale**2 if lag == 0 else 0.0)


@pytest.mark.parametrize("duration", [1, 2, 3, 5])
@pytest.mark.parametrize("distribution", ["normal", "exponential"])
def test_noise_has_the_requested_autocovariance(duration, distribution):
    weights = None if duration != 3 else [1.0, -0.6, 0.8]
    cn = ConfoundingNoise(duration, distribution=distribution, scale=0.6, weights=weights, seed=duration)
    td = sample_noise_process(cn, batch=64, steps=400, seed=duration)
    noise = td["confounding_noise"][..., 0].double()  # shared confounder: every dim carries it
    assert torch.equal(td["confounding_noise"][..., 0], td["confounding_noise"][..., 1])
    n_rows, n_steps = noise.shape
    smallest_nonzero = min(abs(expected_autocovariance(cn, k)) for k in range(duration))
    for lag in range(duration + 2):
        per_row = (noise[:, : n_steps - lag] * noise[:, lag:]).mean(1)  # mean-0 process
        estimate = per_row.mean().item()
        se = per_row.std().item() / math.sqrt(n_rows)
        expected = expected_autocovariance(cn, lag)
        assert se < 0.1 * smallest_nonzero  # the test has the power to see a wrong lag structure
        assert abs(estimate - expected) < 4.5 * se, (lag, estimate, expected, se)


def test_noise_is_stationary_from_the_first_step():
    cn = ConfoundingNoise(3, distribution="laplace", scale=0.5, seed=11)
    env = TransformedEnv(LinearSystemEnv(noise_scale=0.0, seed=0, batch_size=[20000]), cn, auto_unwrap=False)
    first = env.reset()
    step0 = env.step(first.set("action", torch.zeros(20000, 2)))
    step1 = env.step(step0["next"].clone().set("action", torch.zeros(20000, 2)))
    n0 = step0["confounding_noise"][:, 0].double()
    n1 = step1["confounding_noise"][:, 0].double()
    for value, expected in ((n0.var(), 3 * 0.25), ((n0 * n1).mean(), 2 * 0.25)):
        se = 0.75 * math.sqrt(2 / 20000) * 3  # generous: laplace has kurtosis 6
        assert abs(value.item() - expected) < 4 * se
    # the pre-episode confounders are i.i.d. draws like the current one
    hist = first["confounder_history"][..., 0].double() / 0.5
    torch.testing.assert_close(hist.var(0), torch.ones(3, dtype=torch.float64), atol=0.06, rtol=0)
    assert torch.corrcoef(hist.T).sub(torch.eye(3, dtype=torch.float64)).abs().max() < 0.04


SKEWNESS = {"normal": 0.0, "uniform": 0.0, "laplace": 0.0, "gamma": math.sqrt(2.0), "exponential": 2.0,
            "lognormal": (math.exp(0.25) + 2) * math.sqrt(math.exp(0.25) - 1),
            "beta": 2 * 3 * math.sqrt(8) / (9 * math.sqrt(10))}


@pytest.mark.parametrize("distribution", DISTRIBUTIONS)
def test_confounders_are_standardized(distribution):
    n, scale = 40_000, 2.0
    cn = ConfoundingNoise(1, distribution=distribution, scale=scale, seed=13)
    env = TransformedEnv(LinearSystemEnv(noise_scale=0.0, seed=0, batch_size=[n]), cn, auto_unwrap=False)
    u = (env.reset()["confounder_history"][:, 0, 0].double() / scale).view(40, -1)  # 40 chunks
    mean, var = u.mean(1), u.var(1)
    skew = ((u - mean[:, None]) ** 3).mean(1) / var**1.5

    def check(stat, expected):
        se = stat.std().item() / math.sqrt(len(stat))
        assert abs(stat.mean().item() - expected) < 4.5 * se + 1e-3, (stat.mean().item(), expected, se)

    check(mean, 0.0)
    check(var, 1.0)
    if distribution in SKEWNESS:  # student_t(5) has no finite 6th moment, so no stable skewness SE
        check(skew, SKEWNESS[distribution])


def test_unshared_confounders_and_independent_action_noise():
    cn = ConfoundingNoise(2, scale=0.5, shared=False, action_noise_scale=0.3, seed=9)
    td = sample_noise_process(cn, batch=64, steps=300)
    assert td["confounder"].shape == (64, 300, 2)
    assert_recorded_identities(td, cn)
    u = td["confounder"].reshape(-1, 2).double()
    assert abs(torch.corrcoef(u.T)[0, 1].item()) < 0.03  # one confounder per action dim
    noise = td["confounding_noise"].double()
    for lag, expected in ((0, 2 * 0.25 + 0.09), (1, 0.25), (2, 0.0)):
        est = (noise[:, : 300 - lag] * noise[:, lag:]).mean((1, 2))
        se = est.std().item() / 8
        assert abs(est.mean().item() - expected) < 4.5 * se
    # the residual noise on top of the confounders is e_t ~ N(0, 0.3^2)
    e = noise - td["confounder_history"].double().sum(-2)
    assert abs(e.std().item() - 0.3) < 0.01


def test_zero_scale_records_clean_demonstrations():
    cn = ConfoundingNoise(2, scale=0.0, seed=0)
    td = confounded(make_env("Linear", seed=0), duration=2, scale=0.0).rollout(10, expert())
    assert (td["confounding_noise"] == 0).all()
    assert torch.equal(td["action"], td["expert_action"])
    assert cn.config["scale"] == 0.0
