"""IVFinder: offline annotation ([N, T] and flat), replay buffers, online env state, fit."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from c2l_rl import IVFinder, collect_demonstrations, make_env

from tests.stats.systems import mlp_tcn


def _toy(lengths, T, *, done_at=None):
    """[N, T] data whose observation encodes (row, t) as row * 100 + t; rows padded after their length."""
    N = len(lengths)
    t = torch.arange(T).expand(N, T)
    row = torch.arange(N)[:, None].expand(N, T)
    obs = (row * 100 + t).float()[..., None].repeat(1, 1, 2)
    mask = t < torch.tensor(lengths)[:, None]
    done = torch.zeros(N, T, 1, dtype=torch.bool)
    for i, L in enumerate(lengths):
        done[i, L - 1] = True
    for i, tt in done_at or []:
        done[i, tt] = True
    traj_ids = torch.where(mask, row, torch.full_like(row, -1))
    return TensorDict(
        {"observation": obs, ("next", "done"): done, ("collector", "mask"): mask, ("collector", "traj_ids"): traj_ids,
         "step_count": t[..., None].clone()},
        batch_size=[N, T],
    )


def test_offline_annotation_of_padded_data_with_episode_ends():
    data = _toy([6, 4], 6, done_at=[(0, 2)])  # row 0 holds two episodes: t = 0..2 and 3..5
    out = IVFinder(lag=2)(data.clone())
    mask = out["iv_mask"]
    assert mask.tolist() == [[False, False, True, False, False, True], [False, False, True, True, False, False]]
    iv = out["iv_observation"][..., 0]
    assert iv[0, 2] == 0 and iv[0, 5] == 3  # s_{t-2} within each episode
    assert iv[1, 2] == 100 and iv[1, 3] == 101
    assert (iv[~mask] == 0).all()
    assert (out["iv_lag"] == 2).all() and out["iv_lag"].dtype == torch.int64
    assert out["iv_observation"].shape == data["observation"].shape


def test_flat_data_with_traj_ids_matches_the_nt_layout():
    data = _toy([5, 6, 3], 6)
    nt = IVFinder(lag=1)(data.clone())
    flat = data[data["collector", "mask"]]
    out = IVFinder(lag=1)(flat.clone())
    expected = nt[data["collector", "mask"]]
    assert torch.equal(out["iv_mask"], expected["iv_mask"])
    assert torch.equal(out["iv_observation"], expected["iv_observation"])


def test_flat_interleaved_trajectories_and_incomplete_samples():
    data = _toy([5, 5], 5)
    flat = data.reshape(-1)
    inter = flat[torch.tensor([0, 5, 1, 6, 2, 7, 3, 8, 4, 9])]  # trajectories interleaved, each in time order
    out = IVFinder(lag=2)(inter.clone())
    assert out["iv_observation"][..., 0].tolist() == [0, 0, 0, 0, 0, 100, 1, 101, 2, 102]
    # a random subset (as a replay-buffer sample): step_count shows which pairs are really k apart
    subset = flat[torch.tensor([0, 2, 3, 7, 9])]
    out = IVFinder(lag=2)(subset.clone())
    assert out["iv_mask"].tolist() == [False, True, False, False, True]  # 2<-0 and 9<-7 are 2 steps apart
    assert out["iv_observation"][..., 0].tolist() == [0, 0, 0, 0, 102]
    # without step counts the flat layout must be complete: positions within a trajectory are used
    out = IVFinder(lag=2)(inter.exclude("step_count"))
    assert out["iv_observation"][..., 0].tolist() == [0, 0, 0, 0, 0, 100, 1, 101, 2, 102]


def test_replay_buffer_annotates_on_extend_and_keeps_it_on_sample():
    data = _toy([8, 8, 8], 8)
    flat = data[data["collector", "mask"]]
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), transform=IVFinder(lag=3), batch_size=16)
    rb.extend(flat)
    sample = rb.sample()
    obs, iv, mask = sample["observation"][..., 0], sample["iv_observation"][..., 0], sample["iv_mask"]
    t = sample["step_count"][..., 0]
    assert torch.equal(mask, t >= 3)
    assert torch.equal(iv[mask], obs[mask] - 3)  # observation encodes t, so s_{t-3} = obs - 3
    assert (iv[~mask] == 0).all()


def test_online_env_state_matches_offline_annotation():
    env = make_env("Linear", seed=0).append_transform(IVFinder(lag=3))
    check_env_specs(env)
    td = env.rollout(12)
    assert td["iv_mask"].tolist() == [False] * 3 + [True] * 9
    assert torch.equal(td["iv_observation"][3:], td["observation"][:-3])
    assert (td["iv_observation"][:3] == 0).all()
    assert torch.equal(td["next", "iv_observation"][2:], td["observation"][:-2])
    offline = IVFinder(lag=3)(td.exclude("iv_observation", "iv_mask", "iv_lag").unsqueeze(0))
    assert torch.equal(offline["iv_observation"][0], td["iv_observation"])
    assert torch.equal(offline["iv_mask"][0], td["iv_mask"])


def test_online_batched_env_with_partial_resets():
    env = TransformedEnv(SerialEnv(2, lambda: make_env("Linear", seed=0)), IVFinder(lag=2), auto_unwrap=False)
    check_env_specs(env)
    td = env.reset()
    for _ in range(3):
        td = step_mdp(env.rand_step(td))
    history_before = td["iv_history"].clone()
    assert td["iv_mask"].tolist() == [True, True]
    reset = td.clone()
    reset["_reset"] = torch.tensor([[True], [False]])
    out = env.reset(reset, set_state=False)  # the Linear env's sim_state is not restored: a fresh start
    assert out["iv_mask"].tolist() == [False, True]  # only env 0 restarts its count
    assert torch.equal(out["iv_history"][1], history_before[1])
    assert torch.equal(out["iv_history"][0, 0], out["observation"][0])
    assert (out["iv_history"][0, 1:] == 0).all()


def test_online_through_a_collector_resets_at_episode_ends():
    from torchrl.collectors import Collector

    env = make_env("Linear", seed=1, max_steps=5).append_transform(IVFinder(lag=2))
    collector = Collector(env, None, frames_per_batch=12, total_frames=12)
    batch = next(iter(collector))
    collector.shutdown()
    t = batch["step_count"][..., 0]
    assert torch.equal(batch["iv_mask"], t >= 2)
    valid = batch["iv_mask"].nonzero().flatten()
    assert torch.equal(batch["iv_observation"][valid], batch["observation"][valid - 2])


def test_fit_finds_the_lag_and_reports_failure():
    env = make_env("Linear", batch_size=(10,), max_steps=500, seed=2)
    data = collect_demonstrations(env, env.base_env.expert_policy(), 10, max_steps=500, seed=2,
                                  confounding=dict(duration=4, distribution="laplace", scale=0.5))
    finder = IVFinder(max_lag=5, search_kwargs=dict(seed=0, regression="linear")).fit(data)  # linear expert
    assert finder.lag == 3
    assert finder.search_result.lag == 3 and finder.search_result.calibrated is True
    out = finder(data.clone())
    assert (out["iv_lag"] == 3).all()
    with pytest.raises(ValueError, match="every lag 1..2 was rejected"):
        IVFinder(max_lag=2, search_kwargs=dict(seed=0, regression="linear")).fit(data)


def test_fit_passes_the_placebo_warning_on():
    data = mlp_tcn(12, 600, 1, seed=610, scale=0.6)  # a linear l of an MLP expert: not calibrated
    finder = IVFinder(max_lag=3, search_kwargs=dict(seed=0, regression="linear"))
    with pytest.warns(UserWarning, match="rejects the placebo lags 4, 5"):
        with pytest.raises(ValueError, match="every lag 1..3 was rejected"):
            finder.fit(data)
    assert finder.search_result.calibrated is False


def test_validation():
    with pytest.raises(ValueError, match="lag must be an integer >= 1"):
        IVFinder(lag=0)
    with pytest.raises(ValueError, match="max_lag"):
        IVFinder(max_lag=0)
    with pytest.raises(ValueError, match="search_kwargs must not set"):
        IVFinder(search_kwargs=dict(max_lag=3))
    with pytest.raises(RuntimeError, match="no lag yet"):
        IVFinder()(_toy([3], 3))
    with pytest.raises(ValueError, match="traj_ids"):
        IVFinder(lag=1)(TensorDict({"observation": torch.zeros(4, 2)}, batch_size=[4]))
    with pytest.raises(ValueError, match="batch size"):
        IVFinder(lag=1)(TensorDict({"observation": torch.zeros(2, 2, 2, 1)}, batch_size=[2, 2, 2]))
