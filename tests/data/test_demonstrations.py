"""Tests of demonstration collection, storage and summaries."""
from __future__ import annotations

import json
import math
import warnings

import pytest
import torch
from torchrl.data import Bounded
from torchrl.envs import StepCounter, TransformedEnv

from c2l_rl import ConfoundingNoise, make_env
from c2l_rl.data.demonstrations import (
    METADATA_FILE,
    REQUIRED_KEYS,
    collect_demonstrations,
    format_summary,
    load_demonstration_metadata,
    load_demonstrations,
    make_confounded_env,
    noise_autocorrelation,
    save_demonstrations,
    summarize_demonstrations,
)
from c2l_rl.envs.linear import LinearSystemEnv

EXPERT = LinearSystemEnv().expert_policy()
CONFOUNDING = dict(duration=3, distribution="laplace", scale=0.4)


class VariableLengthFactory:
    """Builds Linear envs whose episodes last 6, 9, 13, ... steps (one limit per call)."""

    def __init__(self, limits=(6, 9, 13)):
        self.limits, self.given = limits, []

    def __call__(self):
        limit = self.limits[len(self.given) % len(self.limits)]
        self.given.append(limit)
        return make_env("Linear", max_steps=limit)

    def completion_order(self, num_envs, n):
        """Lengths of the first n episodes to finish (ties: lower env index first)."""
        workers = self.given[-num_envs:]  # SerialEnv may build one env for its specs first
        ends = sorted((k * limit - 1, w, limit) for w, limit in enumerate(workers) for k in range(1, 50))
        return [limit for _, _, limit in ends[:n]]


class BoundedLinearEnv(LinearSystemEnv):
    def _make_specs(self):
        super()._make_specs()
        self.action_spec = Bounded(low=-0.2, high=0.2, shape=(self.action_dim,), dtype=torch.float32)


def test_collects_exactly_n_trajectories_in_completion_order():
    factory = VariableLengthFactory()
    data = collect_demonstrations(factory, EXPERT, 5, max_steps=20, seed=0, num_envs=3, confounding=CONFOUNDING)
    expected_lengths = factory.completion_order(3, 5)
    assert sorted(set(expected_lengths)) == [6, 9, 13]
    assert data.shape == (5, 13)
    mask = data["collector", "mask"]
    assert mask.sum(1).tolist() == expected_lengths
    for i, length in enumerate(mask.sum(1).tolist()):
        assert mask[i, :length].all() and not mask[i, length:].any()
        assert (data["collector", "traj_ids"][i, :length] == i).all()
        assert (data["collector", "traj_ids"][i, length:] == -1).all()
        assert data["next", "done"][i, length - 1].all() and not data["next", "done"][i, : length - 1].any()
        assert data["step_count"][i, :length].squeeze(-1).tolist() == list(range(length))
    padded = data[~mask]
    assert all((v == 0).all() for v in padded.exclude(("collector", "traj_ids")).values(True, True))
    for key in (*REQUIRED_KEYS, "sim_state", ("next", "sim_state"), "confounder_history"):
        assert key in data.keys(True), key
    real = data[mask]
    torch.testing.assert_close(real["action"] - real["expert_action"], real["confounding_noise"], rtol=0, atol=1e-6)
    torch.testing.assert_close(real["expert_action"], EXPERT(real.select("observation").clone())["action"])
    assert torch.equal(real["executed_action"], real["action"])  # the Linear env is unbounded


def test_collection_is_deterministic_for_a_seed():
    def run(seed):
        return collect_demonstrations("Linear", EXPERT, 3, max_steps=15, seed=seed, num_envs=2,
                                      confounding=CONFOUNDING)

    a, b, c = run(1), run(1), run(2)
    assert (a == b).all()
    assert not torch.equal(a["confounder"], c["confounder"])
    assert not torch.equal(a["observation"][:, 0], c["observation"][:, 0])


def test_env_instance_with_its_own_confounding_is_truncated_at_max_steps():
    env = make_confounded_env("Linear", duration=2, scale=0.3, seed=0, max_steps=200)
    data = collect_demonstrations(env, EXPERT, 2, max_steps=12, seed=3)
    assert data.shape == (2, 12) and data["collector", "mask"].all()
    assert data["next", "truncated"][:, -1].all()
    assert isinstance(env.transform, ConfoundingNoise)  # the caller's env is left as it was, and usable
    assert env.rollout(3, EXPERT)["expert_action"].shape == (3, 2)


def test_clipping_is_recorded_and_summarised():
    def factory():
        return TransformedEnv(BoundedLinearEnv(noise_scale=0.0), StepCounter(30))

    data = collect_demonstrations(factory, EXPERT, 4, max_steps=30, seed=0,
                                  confounding=dict(duration=2, scale=0.3))
    real = data[data["collector", "mask"]]
    assert torch.equal(real["executed_action"], real["action"].clamp(-0.2, 0.2))
    summary = summarize_demonstrations(data)
    expected = (real["executed_action"] != real["action"]).double().mean().item()
    assert summary["clipped_fraction"] == pytest.approx(expected)
    assert 0 < summary["clipped_fraction"] < 1


def test_summary_statistics():
    def vectorised():  # one env holding 8 copies of the system
        return TransformedEnv(LinearSystemEnv(batch_size=[8]), StepCounter(100))

    cn = dict(duration=2, distribution="normal", scale=0.5)
    data = collect_demonstrations(vectorised, EXPERT, 40, max_steps=100, seed=0, confounding=cn)
    summary = summarize_demonstrations(data)
    assert summary["num_trajectories"] == 40 and summary["num_steps"] == 4000 and summary["max_length"] == 100
    returns = data["next", "reward"].squeeze(-1).sum(1).double()
    assert summary["mean_return"] == pytest.approx(returns.mean().item(), rel=1e-6)
    assert summary["std_return"] == pytest.approx(returns.std().item(), rel=1e-6)
    assert summary["duration"] == 2
    assert summary["clipped_fraction"] == 0.0
    # MA(1) with unit weights: std = scale * sqrt(2), autocorrelation 1, 1/2, 0, 0
    assert summary["noise_std"] == pytest.approx(0.5 * math.sqrt(2), rel=0.05)
    acorr = summary["noise_autocorrelation"]
    assert len(acorr) == 5 and acorr[0] == 1.0
    assert acorr[1] == pytest.approx(0.5, abs=0.05)
    assert max(abs(v) for v in acorr[2:]) < 0.05
    table = format_summary(summary)
    assert "clipped_fraction" in table and "noise autocorrelation, lag 1" in table


def test_noise_autocorrelation_ignores_pairs_across_padding():
    x = torch.zeros(2, 6, 1)
    x[0, :3, 0] = torch.tensor([1.0, -1.0, 1.0])
    x[1, :, 0] = torch.tensor([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
    mask = torch.tensor([[True] * 3 + [False] * 3, [True] * 6])
    r = noise_autocorrelation(x, mask, 3)
    mean = 1 / 9  # mean over the 9 real steps
    c = x[mask].squeeze(-1) - mean
    acov0 = (c**2).mean()
    a = c[:3], c[3:]
    acov1 = (torch.cat([a[0][:-1] * a[0][1:], a[1][:-1] * a[1][1:]])).mean()
    assert r[1].item() == pytest.approx((acov1 / acov0).item())
    with pytest.raises(ValueError, match=r"\[N, T, D\]"):
        noise_autocorrelation(x[0], mask[0], 1)


def test_save_load_round_trip_is_exact(tmp_path):
    data = collect_demonstrations(VariableLengthFactory(), EXPERT, 4, max_steps=20, seed=0, num_envs=3,
                                  confounding=CONFOUNDING)
    meta = {"env": "Linear", "confounding": CONFOUNDING, "seed": 0}
    path = save_demonstrations(data, tmp_path / "demos", metadata=meta)
    loaded = load_demonstrations(path)
    assert set(loaded.keys(True, True)) == set(data.keys(True, True))
    for key in data.keys(True, True):
        assert loaded[key].dtype == data[key].dtype and torch.equal(loaded[key], data[key]), key
    loaded.set("iv_lag", torch.zeros(loaded.shape, dtype=torch.int64))  # unlocked: annotations can be added
    record = load_demonstration_metadata(path)
    assert record["env"] == "Linear" and record["confounding"] == CONFOUNDING and record["seed"] == 0
    assert record["shape"] == [4, 13] and record["num_steps"] == int(data["collector", "mask"].sum())
    assert "torchrl" in record["versions"]
    assert json.loads((path / METADATA_FILE).read_text()) == record

    with pytest.raises(ValueError, match="overwrite=True"):
        save_demonstrations(data, path)
    save_demonstrations(data[:2], path, overwrite=True)
    assert load_demonstrations(path).shape[0] == 2
    (tmp_path / "other").mkdir()
    with pytest.raises(ValueError, match="refusing"):
        save_demonstrations(data, tmp_path / "other", overwrite=True)
    with pytest.raises(ValueError, match="not a demonstrations directory"):
        load_demonstrations(tmp_path / "other")
    with pytest.raises(ValueError, match="JSON"):
        save_demonstrations(data, tmp_path / "x", metadata={"f": object()})
    with pytest.raises(ValueError, match="missing the keys"):
        save_demonstrations(data.exclude("expert_action"), tmp_path / "y")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(num_trajectories=0), "num_trajectories"),
        (dict(max_steps=0), "max_steps"),
        (dict(num_envs=0), "num_envs"),
        (dict(seed=-1), "seed"),
        (dict(seed=None), "seed"),
        (dict(confounding=None), "pass confounding="),
        (dict(confounding=[1, 2]), "ConfoundingNoise or a dict"),
        (dict(confounding=dict(duration=0)), "duration"),
        (dict(policy=3), "policy"),
        (dict(env=3), "env must be"),
    ],
)
def test_invalid_arguments(kwargs, match):
    args = dict(env="Linear", policy=EXPERT, num_trajectories=2, max_steps=5, seed=0, confounding=CONFOUNDING)
    args.update(kwargs)
    env, policy, n = args.pop("env"), args.pop("policy"), args.pop("num_trajectories")
    with pytest.raises(ValueError, match=match):
        collect_demonstrations(env, policy, n, **args)


def test_misplaced_confounding_is_refused():
    with pytest.raises(ValueError, match="already has a ConfoundingNoise"):
        collect_demonstrations(make_confounded_env("Linear", seed=0), EXPERT, 1, max_steps=5, seed=0,
                               confounding=CONFOUNDING)
    with pytest.raises(ValueError, match="factory"):
        collect_demonstrations(make_env("Linear"), EXPERT, 1, max_steps=5, seed=0, num_envs=2,
                               confounding=CONFOUNDING)

    def confounded_factory():
        return make_confounded_env("Linear", seed=0)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ValueError, match="clean"):
            collect_demonstrations(confounded_factory, EXPERT, 1, max_steps=5, seed=0, num_envs=2,
                                   confounding=CONFOUNDING)


def test_lunar_lander_demonstrations_record_clipped_actions_and_sim_state():
    pytest.importorskip("Box2D")
    try:
        make_env("LunarLanderContinuous")
    except ImportError as err:  # pragma: no cover - envs not installed
        pytest.skip(str(err))
    policy = ConstantPolicy([0.2, 0.9])  # near the upper bound: the noise clips often
    data = collect_demonstrations("LunarLanderContinuous", policy, 2, max_steps=60, seed=0,
                                  confounding=dict(duration=2, scale=0.5))
    real = data[data["collector", "mask"]]
    assert real["sim_state"].dtype == torch.float64
    assert torch.equal(real["executed_action"], real["action"].clamp(-1.0, 1.0))
    assert (real["executed_action"] != real["action"]).any()
    assert torch.equal(real["expert_action"], torch.tensor([0.2, 0.9]).expand_as(real["expert_action"]))
    assert torch.equal(data["next", "sim_state"][:, :-1][data["collector", "mask"][:, 1:]],
                       data["sim_state"][:, 1:][data["collector", "mask"][:, 1:]])


class ConstantPolicy(torch.nn.Module):
    def __init__(self, action):
        super().__init__()
        self.register_buffer("value", torch.tensor(action))

    def forward(self, td):
        td.set("action", self.value.expand(*td.batch_size, -1).clone())
        return td
