"""resample_from_iv (simulator rollouts from s_{t-k}) and ResamplingIVLoss (C2L, DoubIL)."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase, PendulumEnv, SerialEnv

from c2l_rl import ResamplingIVLoss, make_env, resample_from_iv
from c2l_rl.data.resampling import usable_iv_steps


def _clean_expert_data(n=3, t=12, seed=0, **env_kwargs):
    env = make_env("Linear", seed=seed, batch_size=[n], **env_kwargs)
    expert = env.base_env.expert_policy()
    return env.rollout(t, expert), expert, env.base_env


# ------------------------------------------------------------------ resample_from_iv
@pytest.mark.parametrize("lag", [1, 3])
def test_replaying_the_recorded_noise_reproduces_the_recorded_states_exactly(lag):
    data, expert, _ = _clean_expert_data()
    env = make_env("Linear", batch_size=[5])
    out = resample_from_iv(env, expert, data, lag, num_samples=2, noise_seed_index=None)
    res = out["resampled_observation"]
    assert res.shape == (3, 12, 2, 3)
    # equal up to float32 rounding (the policy runs on batches of another size than in the recording)
    for j in range(2):
        torch.testing.assert_close(res[:, lag:, j], data["observation"][:, lag:], rtol=0, atol=1e-6)
    assert (res[:, :lag] == 0).all()


def test_fresh_noise_has_the_conditional_law_of_the_closed_loop():
    """Clean expert data, lag 2: s~_t = M^2 s_{t-2} + M e_1 + e_2 with M = A - B K, e ~ N(0, sigma^2 I)."""
    data, expert, base = _clean_expert_data(n=2, t=8)
    lag, num_samples = 2, 400
    out = resample_from_iv(make_env("Linear", batch_size=[1024]), expert, data, lag,
                           num_samples=num_samples, seed=0)
    res = out["resampled_observation"][:, lag:].double()  # [2, 6, S, 3]
    M = torch.as_tensor(base.closed_loop_matrix)
    z = data["observation"][:, :-lag].double()
    mean = z @ (M @ M).T
    sigma = base.noise_scale
    cov = sigma**2 * (torch.eye(3, dtype=torch.float64) + M @ M.T)
    dev = res - mean.unsqueeze(-2)
    # sample means within 4.5 standard errors of the truth
    se = (torch.diagonal(cov) / num_samples).sqrt()
    assert (dev.mean(-2).abs() / se).max() < 4.5
    # pooled sample covariance within 10% of the truth
    pooled = dev.reshape(-1, 3)
    emp = pooled.T @ pooled / pooled.shape[0]
    assert (emp - cov).abs().max() / cov.abs().max() < 0.1
    # and the rollouts are not the recorded state
    assert (res[..., 0, :] - data["observation"][:, lag:].double()).abs().max() > 0


def test_same_seed_reproduces_and_batching_does_not_change_the_result():
    """Exact reproduction with the same seed; other env batchings agree up to float32 rounding."""
    data, expert, _ = _clean_expert_data()

    def same(a, b):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
        return True

    kwargs = dict(num_samples=3, seed=7)
    ref = resample_from_iv(make_env("Linear", batch_size=[1024]), expert, data.clone(), 2, **kwargs)
    ref = ref["resampled_observation"]
    again = resample_from_iv(make_env("Linear", batch_size=[1024]), expert, data.clone(), 2, **kwargs)
    assert torch.equal(again["resampled_observation"], ref)
    padded = resample_from_iv(make_env("Linear", batch_size=[7]), expert, data.clone(), 2, **kwargs)  # 90 % 7 != 0
    assert same(padded["resampled_observation"], ref)
    single = resample_from_iv(make_env("Linear"), expert, data.clone(), 2, **kwargs)
    assert same(single["resampled_observation"], ref)
    serial = resample_from_iv(SerialEnv(2, lambda: make_env("Linear")), expert, data.clone(), 2, **kwargs)
    assert same(serial["resampled_observation"], ref)
    built = []

    def factory(batch):
        built.append(batch)
        return make_env("Linear", batch_size=[batch])

    from_factory = resample_from_iv(factory, expert, data.clone(), 2, batch_size=16, **kwargs)
    assert same(from_factory["resampled_observation"], ref) and built == [16]
    other = resample_from_iv(make_env("Linear", batch_size=[1024]), expert, data.clone(), 2, num_samples=3, seed=8)
    assert not torch.equal(other["resampled_observation"], ref)
    samples = ref[:, 2:]
    assert (samples[..., 0, :] != samples[..., 1, :]).any(-1).all()  # independent rollouts per sample


def test_uses_iv_mask_and_respects_padding_and_trajectory_ids():
    data, expert, _ = _clean_expert_data()
    data[("collector", "mask")] = torch.ones(3, 12, dtype=torch.bool)
    data[("collector", "mask")][1, 9:] = False
    data[("collector", "traj_ids")] = torch.arange(3)[:, None].expand(3, 12).clone()
    valid = usable_iv_steps(data, 2)
    expected = torch.zeros(3, 12, dtype=torch.bool)
    expected[:, 2:] = True
    expected[1, 9:] = False
    assert torch.equal(valid, expected)
    out = resample_from_iv(make_env("Linear", batch_size=[64]), expert, data, 2, seed=0)
    res = out["resampled_observation"][:, :, 0]
    assert (res[~valid] == 0).all() and (res[valid] != 0).any(-1).all()
    # an iv_mask selecting fewer steps is honoured
    data["iv_mask"] = valid.clone()
    data["iv_mask"][0] = False
    data["iv_lag"] = torch.full((3, 12), 2)
    out = resample_from_iv(make_env("Linear", batch_size=[64]), expert, data, 2, seed=0)
    assert (out["resampled_observation"][0] == 0).all()


class _CounterEnv(EnvBase):
    """x_{t+1} = x_t + a_t; terminates once x >= 3. sim_state = [x, episode_seed, step]."""

    batch_locked = False
    _supports_set_state = True

    def __init__(self):
        super().__init__()
        self.observation_spec = Composite(
            observation=Unbounded(shape=(1,)), sim_state=Unbounded(shape=(3,), dtype=torch.float64)
        )
        self.state_spec = Composite(sim_state=Unbounded(shape=(3,), dtype=torch.float64))
        self.action_spec = Unbounded(shape=(1,))
        self.reward_spec = Unbounded(shape=(1,))
        self._x = 0.0

    def _out(self, **extra):
        sim = torch.tensor([self._x, 0.0, 0.0], dtype=torch.float64)
        return TensorDict(observation=torch.tensor([self._x], dtype=torch.float32), sim_state=sim, **extra)

    def _reset(self, td, **kwargs):
        self._x = float(td["sim_state"][0]) if kwargs.get("set_state") else 0.0
        return self._out()

    def _step(self, td):
        self._x += float(td["action"][0])
        done = torch.tensor([self._x >= 3])
        return self._out(reward=torch.zeros(1), done=done, terminated=done.clone())

    def _set_seed(self, seed):
        pass


def test_a_rollout_that_terminates_keeps_its_terminal_observation():
    data = TensorDict(
        observation=torch.tensor([[[0.0], [2.0], [0.0], [0.0]]]),
        sim_state=torch.tensor([[[0.0, 0, 0], [2.0, 0, 0], [0, 0, 0], [0, 0, 0]]], dtype=torch.float64),
        batch_size=[1, 4],
    )
    step_one = TensorDictModule(lambda obs: torch.ones_like(obs), in_keys=["observation"], out_keys=["action"])
    out = resample_from_iv(_CounterEnv(), step_one, data, 2, noise_seed_index=None)
    res = out["resampled_observation"][0, :, 0, 0]
    # t=2 rolls from x=0: 0 -> 1 -> 2; t=3 rolls from x=2: 2 -> 3 (terminal) -> frozen at 3, not 4
    assert res.tolist() == [0.0, 0.0, 2.0, 3.0]


def test_input_validation():
    data, expert, _ = _clean_expert_data()
    env = make_env("Linear", batch_size=[8])
    with pytest.raises(ValueError, match="lag must be an integer >= 1"):
        resample_from_iv(env, expert, data, 0)
    with pytest.raises(ValueError, match="num_samples"):
        resample_from_iv(env, expert, data, 1, num_samples=0)
    with pytest.raises(ValueError, match="lag=12 leaves no usable step"):
        resample_from_iv(env, expert, data, 12)
    with pytest.raises(ValueError, match="no 'sim_state'"):
        resample_from_iv(env, expert, data.exclude("sim_state"), 1)
    with pytest.raises(ValueError, match=r"\[N, T\]"):
        resample_from_iv(env, expert, data.reshape(-1), 1)
    annotated = data.clone()
    annotated["iv_mask"] = torch.zeros(3, 12, dtype=torch.bool)
    annotated["iv_mask"][:, 1:] = True
    annotated["iv_lag"] = torch.ones(3, 12, dtype=torch.int64)
    with pytest.raises(ValueError, match="iv_lag"):
        resample_from_iv(env, expert, annotated, 2)
    annotated["iv_lag"] = torch.full((3, 12), 2)
    with pytest.raises(ValueError, match="does not match lag=2"):
        resample_from_iv(env, expert, annotated, 2)
    crossing = data.clone()
    crossing[("collector", "traj_ids")] = torch.zeros(3, 12, dtype=torch.int64)
    crossing[("collector", "traj_ids")][:, 6:] = 1  # two trajectories in one row
    with pytest.raises(ValueError, match="trajectory boundary"):
        resample_from_iv(env, expert, crossing, 2)
    with pytest.raises(ValueError, match="cannot be restored"):
        resample_from_iv(PendulumEnv(), expert, data, 1)
    with pytest.raises(ValueError, match="noise_seed_index"):
        resample_from_iv(env, expert, data, 1, noise_seed_index=9)


# ------------------------------------------------------------------ ResamplingIVLoss
def _loss_batch(n=4, t=6, s=4, ds=3, da=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    iv_mask = torch.ones(n, t, dtype=torch.bool)
    iv_mask[:, 0] = False
    mask = torch.ones(n, t, dtype=torch.bool)
    mask[2, -1] = False
    return TensorDict(
        {
            "action": torch.randn(n, t, da, generator=g),
            "resampled_observation": torch.randn(n, t, s, ds, generator=g),
            "iv_mask": iv_mask & mask,
            ("collector", "mask"): mask,
        },
        batch_size=[n, t],
    )


def _actor(seed=0):
    torch.manual_seed(seed)
    return TensorDictModule(nn.Linear(3, 2), in_keys=["observation"], out_keys=["action"])


def test_mse_and_double_sample_values():
    actor = _actor()
    data = _loss_batch()
    valid = data["iv_mask"] & data["collector", "mask"]
    pred = actor.module(data["resampled_observation"][valid])  # [V, S, da]
    r = pred - data["action"][valid].unsqueeze(-2)
    mse = ResamplingIVLoss(actor)(data)
    torch.testing.assert_close(mse["loss_actor"], r.pow(2).mean())
    dbl = ResamplingIVLoss(actor, double_sample=True)(data)
    torch.testing.assert_close(dbl["loss_actor"], (r[:, :2].mean(1) * r[:, 2:].mean(1)).mean())
    torch.testing.assert_close(dbl["resampled_mse"], r.pow(2).mean())


def test_masked_steps_are_ignored_even_when_nan():
    actor = _actor()
    data = _loss_batch()
    loss = ResamplingIVLoss(actor, double_sample=True)
    invalid = ~(data["iv_mask"] & data["collector", "mask"])
    corrupted = data.clone()
    corrupted["resampled_observation"][invalid] = float("nan")
    corrupted["action"][invalid] = float("nan")
    for batch in (data, corrupted):
        loss.zero_grad()
        loss(batch)["loss_actor"].backward()
        grads = [p.grad.clone() for p in loss.parameters()]
        if batch is data:
            reference = grads
    for a, b in zip(reference, grads):
        torch.testing.assert_close(a, b)
    flat = data.reshape(-1)
    torch.testing.assert_close(loss(flat)["loss_actor"], loss(data)["loss_actor"])


def test_double_sample_removes_the_attenuation_of_the_single_sample_regression():
    """a = W s + confounding; s~ = m(z) + rollout noise. Only the double sample recovers W."""
    g = torch.Generator().manual_seed(0)
    n, s_count = 10000, 4
    z = torch.randn(n, 3, generator=g)
    mean_s = z @ torch.tensor([[1.0, 0.3, 0.0], [0.0, 1.0, 0.2], [0.1, 0.0, 1.0]])
    u = torch.randn(n, 1, generator=g)
    s = mean_s + 0.6 * torch.randn(n, 3, generator=g) + u  # recorded, confounded states
    W = torch.tensor([[1.0, -0.5, 0.25], [0.5, 1.0, -1.0]])
    a = s @ W.T + 1.5 * u
    resampled = mean_s.unsqueeze(1) + 0.6 * torch.randn(n, s_count, 3, generator=g)  # fresh, unconfounded
    data = TensorDict(action=a, resampled_observation=resampled, iv_mask=torch.ones(n, dtype=torch.bool),
                      batch_size=[n])
    errors = {}
    for double in (False, True):
        torch.manual_seed(0)
        lin = nn.Linear(3, 2)
        loss = ResamplingIVLoss(lin, double_sample=double)
        opt = torch.optim.LBFGS(lin.parameters(), max_iter=50, line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            value = loss(data)["loss_actor"]
            value.backward()
            return value

        opt.step(closure)  # both losses are quadratic in a linear actor: L-BFGS solves them exactly
        errors[double] = float((lin.weight.detach() - W).norm() / W.norm())
    assert errors[True] < 0.1  # measured 0.04 (0.025-0.056 over seeds 0-3)
    assert errors[False] > 0.2  # errors-in-variables shrinkage, measured 0.28-0.31
    # BC on the recorded states is biased by the confounder
    bc = torch.linalg.lstsq(torch.cat([s, torch.ones(n, 1)], 1), a).solution.T[:, :3]
    assert float((bc - W).norm() / W.norm()) > 0.2


def test_set_keys_and_validation():
    actor = _actor()
    data = _loss_batch()
    loss = ResamplingIVLoss(actor, double_sample=True)
    expected = loss(data)["loss_actor"]
    renamed = TensorDict(
        {"a": data["action"], ("rs", "obs"): data["resampled_observation"], "ok": data["iv_mask"],
         "real": data["collector", "mask"]},
        batch_size=data.batch_size,
    )
    loss.set_keys(action="a", resampled_observation=("rs", "obs"), iv_mask="ok", mask="real")
    torch.testing.assert_close(loss(renamed)["loss_actor"], expected)
    with pytest.raises(KeyError, match="resample_from_iv"):
        loss(renamed.exclude(("rs", "obs")))
    loss = ResamplingIVLoss(actor, double_sample=True)
    one_sample = data.clone()
    one_sample["resampled_observation"] = data["resampled_observation"][:, :, :1]
    with pytest.raises(ValueError, match="at least 2 resampled states"):
        loss(one_sample)
    flat_resampled = data.clone()
    flat_resampled["resampled_observation"] = data["resampled_observation"][:, :, 0]
    with pytest.raises(ValueError, match=r"\[\*batch, S, ds\]"):
        loss(flat_resampled)
    with pytest.raises(ValueError, match="one action per resampled state"):
        ResamplingIVLoss(nn.Linear(3, 4))(data)
    assert ResamplingIVLoss(actor).double_sample is False
