"""resample_from_iv: simulator rollouts from s_{t-k}, their law, reproduction, masking and memory sizing."""
from __future__ import annotations

from functools import partial

import numpy as np
import pytest
import scipy.linalg
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase, PendulumEnv, SerialEnv

from c2l_rl import ConfoundingNoise, IVFinder, collect_demonstrations, load_expert, make_env, resample_from_iv
from c2l_rl.data.resampling import usable_iv_steps
from c2l_rl.envs.rollout import ROLLOUT_ENV_FOOTPRINT_MB, RolloutEnvFactory, rollout_batch_size
from c2l_rl.noise import confounded_action_noise


def _clean_expert_data(n=3, t=12, seed=0, lag=None, **env_kwargs):
    env = make_env("Linear", seed=seed, batch_size=[n], **env_kwargs)
    expert = env.base_env.expert_policy()
    data = env.rollout(t, expert)
    if lag is not None:
        data = IVFinder(lag=lag)(data)
    return data, expert, env.base_env


def _bc_policy(data) -> TensorDictModule:
    """Least-squares BC ``a ~ W s + b`` (E[a | s] in a linear-Gaussian system)."""
    s = data["observation"].reshape(-1, data["observation"].shape[-1]).double()
    a = data["action"].reshape(-1, data["action"].shape[-1]).double()
    w = torch.linalg.lstsq(torch.cat([s, torch.ones(len(s), 1, dtype=s.dtype)], 1), a).solution
    lin = nn.Linear(s.shape[1], a.shape[1])
    lin.weight.data, lin.bias.data = w[:-1].T.float(), w[-1].float()
    return TensorDictModule(lin, ["observation"], ["action"])


# ------------------------------------------------------------------ exact replay and the policy-only model
@pytest.mark.parametrize("lag", [1, 3])
def test_replaying_the_recorded_noise_reproduces_the_recorded_states_exactly(lag):
    data, expert, _ = _clean_expert_data(lag=lag)
    env = make_env("Linear", batch_size=[5])
    for model in ("policy", "residual_blocks"):  # the expert's residuals on its own clean data are zero
        out = resample_from_iv(env, expert, data.clone(), num_samples=2, action_model=model,
                               simulator_noise="recorded")
        res = out["resampled_observation"]
        assert res.shape == (3, 12, 2, 3)
        # equal up to float32 rounding (the policy runs on batches of another size than in the recording)
        for j in range(2):
            torch.testing.assert_close(res[:, lag:, j], data["observation"][:, lag:], rtol=0, atol=1e-6)
        assert (res[:, :lag] == 0).all()


@pytest.mark.parametrize("lag", [1, 3])
def test_the_recorded_confounders_as_action_noise_replay_confounded_demonstrations_exactly(lag):
    """action_noise is added to the policy's actions of each rollout: the clean expert with the demonstrations' own
    confounding noise (rollouts in usable-step order, S per step) and the recorded simulator noise reproduces the
    confounded states; fresh confounders (the oracle resampler) move them."""
    env = make_env("Linear", seed=0, batch_size=[3]).append_transform(ConfoundingNoise(3, scale=0.3, seed=0))
    expert = env.base_env.expert_policy()
    data = IVFinder(lag=lag)(env.rollout(12, expert))
    n, t = data["iv_mask"].nonzero(as_tuple=True)
    steps = t[:, None] - lag + torch.arange(lag)  # actions t-k .. t-1 of each usable step
    recorded = data["confounding_noise"][n[:, None], steps].repeat_interleave(2, dim=0)  # [V * S, k, da]
    seen = []

    def replay(rollouts, k, seed):
        seen.append((rollouts, k, seed))
        return recorded

    out = resample_from_iv(make_env("Linear", batch_size=[5]), expert, data.clone(), num_samples=2,
                           action_model="policy", simulator_noise="recorded", action_noise=replay, seed=0)
    assert seen[0][:2] == (recorded.shape[0], lag)
    for j in range(2):
        torch.testing.assert_close(out["resampled_observation"][:, lag:, j], data["observation"][:, lag:],
                                   rtol=0, atol=1e-5)
    fresh = resample_from_iv(
        make_env("Linear", batch_size=[5]), expert, data.clone(), num_samples=2, action_model="policy",
        simulator_noise="recorded", seed=0,
        action_noise=lambda r, k, seed: confounded_action_noise(ConfoundingNoise(3, scale=0.3).config, r, k, 2,
                                                                seed=seed))
    moved = (fresh["resampled_observation"][:, lag:] - out["resampled_observation"][:, lag:]).abs()
    assert bool((moved.amax(-1) > 1e-3).all())  # every draw moved by fresh confounders
    with pytest.raises(ValueError, match="action_model='policy'"):
        resample_from_iv(env, expert, data.clone(), action_noise=replay)
    with pytest.raises(ValueError, match=r"\[rollouts, k, da\]"):
        resample_from_iv(make_env("Linear", batch_size=[5]), expert, data.clone(), action_model="policy",
                         action_noise=lambda r, k, seed: torch.zeros(r, k + 1, 2))


def test_policy_model_with_fresh_noise_has_the_conditional_law_of_the_closed_loop():
    """Clean expert data, lag 2: s~_t = M^2 s_{t-2} + M e_1 + e_2 with M = A - B K, e ~ N(0, sigma^2 I)."""
    data, expert, base = _clean_expert_data(n=2, t=8, lag=2)
    lag, num_samples = 2, 400
    out = resample_from_iv(make_env("Linear", batch_size=[1024]), expert, data, num_samples=num_samples, seed=0,
                           action_model="policy")
    res = out["resampled_observation"][:, lag:].double()  # [2, 6, S, 3]
    M = torch.as_tensor(base.closed_loop_matrix)
    z = data["observation"][:, :-lag].double()
    mean = z @ (M @ M).T
    sigma = base.noise_scale
    cov = sigma**2 * (torch.eye(3, dtype=torch.float64) + M @ M.T)
    dev = res - mean.unsqueeze(-2)
    se = (torch.diagonal(cov) / num_samples).sqrt()
    assert (dev.mean(-2).abs() / se).max() < 4.5  # sample means within 4.5 standard errors of the truth
    pooled = dev.reshape(-1, 3)
    emp = pooled.T @ pooled / pooled.shape[0]
    assert (emp - cov).abs().max() / cov.abs().max() < 0.1  # pooled sample covariance within 10%


# ------------------------------------------------------------------ the k-step law on confounded Linear data
CONF_D, CONF_SCALE, LAW_N, LAW_T, WARMUP = 3, 0.3, 64, 160, 40


def _stationary_law(base, k: int):
    """Analytic ``E[s_t | s_{t-k}] = C s_{t-k}`` and ``Cov(s_t | s_{t-k})`` of the 3-TCN confounded closed loop.

    Augmented state ``x_t = (s_t, u_{t-1}, u_{t-2})``: ``s_{t+1} = M s_t + b (u_t + u_{t-1} + u_{t-2}) + e_t``
    with ``M = A - B K`` and ``b = B 1`` (one confounder shared by both action dimensions); its
    stationary covariance solves a discrete Lyapunov equation.
    """
    ds, M, b = base.state_dim, base.closed_loop_matrix, base.B @ np.ones(base.action_dim)
    n = ds + CONF_D - 1
    F = np.zeros((n, n))
    F[:ds, :ds] = M
    F[:ds, ds:] = b[:, None]
    F[ds + 1, ds] = 1.0
    G = np.zeros((n, 1 + ds))
    G[:ds, 0], G[:ds, 1:], G[ds, 0] = b, np.eye(ds), 1.0
    Q = np.diag([CONF_SCALE**2] + [base.noise_scale**2] * ds)
    P = scipy.linalg.solve_discrete_lyapunov(F, G @ Q @ G.T)
    cross = (np.linalg.matrix_power(F, k) @ P)[:ds, :ds]
    C = cross @ np.linalg.inv(P[:ds, :ds])
    return torch.as_tensor(C), torch.as_tensor(P[:ds, :ds] - C @ cross.T)


def _linear_fit(x, y):
    """OLS ``y ~ C x + c``: ``(C, residual covariance)``."""
    X = torch.cat([x, torch.ones(x.shape[0], 1, dtype=x.dtype)], 1)
    W = torch.linalg.lstsq(X, y).solution
    r = y - X @ W
    return W[:-1].T, r.T @ r / r.shape[0]


@pytest.fixture(scope="module")
def stationary_confounded():
    """Confounded Linear demonstrations without their transient (first 40 steps dropped): a stationary process."""
    env = make_env("Linear", batch_size=[LAW_N], max_steps=LAW_T + WARMUP)
    expert = env.base_env.expert_policy()
    data = collect_demonstrations(env, expert, LAW_N, max_steps=LAW_T + WARMUP, seed=0,
                                  frames_per_batch=LAW_N * (LAW_T + WARMUP),
                                  confounding=dict(duration=CONF_D, distribution="normal", scale=CONF_SCALE))
    return data[:, WARMUP:].clone(), env.base_env


@pytest.mark.parametrize("lag", [1, 2])
def test_residual_blocks_reproduce_the_demonstrations_conditional_law(stationary_confounded, lag):
    """s~_t given s_{t-k} has the analytic conditional mean and covariance of the confounded system.

    The BC policy alone (``action_model="policy"``) misses the confounders' variance entirely, and
    unconditioned blocks miss their correlation with the instrument (the k = 2 mean).
    """
    data, base = stationary_confounded
    C, cond_cov = _stationary_law(base, lag)
    annotated = IVFinder(lag=lag)(data.clone())
    bc = _bc_policy(data)
    z = data["observation"][:, :-lag].reshape(-1, 3).double()
    data_C, data_cov = _linear_fit(z, data["observation"][:, lag:].reshape(-1, 3).double())
    # the analytic law is right about the data (sampling error ~0.5-1%)
    assert (data_C - C).norm() / C.norm() < 0.02
    assert (data_cov - cond_cov).abs().max() / cond_cov.abs().max() < 0.05

    def law(**kwargs):
        out = resample_from_iv(make_env("Linear", batch_size=[4096]), bc, annotated.clone(), num_samples=4, seed=1,
                               **kwargs)
        draws = out["resampled_observation"][:, lag:].double()  # [N, T - k, S, 3]
        zz = z.reshape(LAW_N, -1, 1, 3).expand(-1, -1, 4, -1).reshape(-1, 3)
        fit_C, fit_cov = _linear_fit(zz, draws.reshape(-1, 3))
        return float((fit_C - C).norm() / C.norm()), float((fit_cov - cond_cov).abs().max() / cond_cov.abs().max())

    mean_err, cov_err = law()
    assert mean_err < 0.03 and cov_err < 0.06, (mean_err, cov_err)  # measured 0.007-0.013, 0.006-0.021
    _, policy_cov_err = law(action_model="policy")
    assert policy_cov_err > 0.5, policy_cov_err  # measured 0.77-0.97: only the state noise is left
    if lag == 2:
        marginal_mean_err, _ = law(conditional=False)
        assert marginal_mean_err > 0.2, marginal_mean_err  # measured 0.34


def test_draws_differ_in_a_simulator_without_in_step_randomness():
    """noise_scale=0 makes the Linear env deterministic (like the Bullet envs): only the action model can vary."""
    env = make_env("Linear", batch_size=[16], max_steps=30, noise_scale=0.0)
    expert = env.base_env.expert_policy()
    data = collect_demonstrations(env, expert, 16, max_steps=30, seed=0, frames_per_batch=16 * 30,
                                  confounding=dict(duration=3, distribution="normal", scale=0.3))
    annotated = IVFinder(lag=2)(data)
    bc = _bc_policy(data)
    rollout = make_env("Linear", batch_size=[256], noise_scale=0.0)
    blocks = resample_from_iv(rollout, bc, annotated.clone(), num_samples=2, seed=0)["resampled_observation"]
    policy = resample_from_iv(rollout, bc, annotated.clone(), num_samples=2, seed=0,
                              action_model="policy")["resampled_observation"]
    valid = annotated["iv_mask"]
    assert (blocks[valid][:, 0] != blocks[valid][:, 1]).any(-1).all()  # every step's two draws differ
    assert torch.equal(policy[valid][:, 0], policy[valid][:, 1])  # the deterministic BC rollout: identical


# ------------------------------------------------------------------ reproduction, batching, masking
def test_same_seed_reproduces_and_batching_does_not_change_the_result():
    """Exact reproduction with the same seed; other env batchings agree up to float32 rounding."""
    data, expert, _ = _clean_expert_data(lag=2)

    def same(a, b):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
        return True

    kwargs = dict(num_samples=3, seed=7, action_model="policy")
    ref = resample_from_iv(make_env("Linear", batch_size=[1024]), expert, data.clone(), **kwargs)
    ref = ref["resampled_observation"]
    again = resample_from_iv(make_env("Linear", batch_size=[1024]), expert, data.clone(), **kwargs)
    assert torch.equal(again["resampled_observation"], ref)
    padded = resample_from_iv(make_env("Linear", batch_size=[7]), expert, data.clone(), **kwargs)  # 90 % 7 != 0
    assert same(padded["resampled_observation"], ref)
    single = resample_from_iv(make_env("Linear"), expert, data.clone(), **kwargs)
    assert same(single["resampled_observation"], ref)
    serial = resample_from_iv(SerialEnv(2, lambda: make_env("Linear")), expert, data.clone(), **kwargs)
    assert same(serial["resampled_observation"], ref)
    built = []

    def factory(batch):
        built.append(batch)
        return make_env("Linear", batch_size=[batch])

    from_factory = resample_from_iv(factory, expert, data.clone(), batch_size=16, **kwargs)
    assert same(from_factory["resampled_observation"], ref) and built == [16]
    other = resample_from_iv(make_env("Linear", batch_size=[1024]), expert, data.clone(), num_samples=3, seed=8,
                             action_model="policy")
    assert not torch.equal(other["resampled_observation"], ref)
    samples = ref[:, 2:]
    assert (samples[..., 0, :] != samples[..., 1, :]).any(-1).all()  # independent rollouts per sample
    # the residual-block model reproduces exactly too
    blocks = [resample_from_iv(make_env("Linear", batch_size=[64]), expert, data.clone(), num_samples=3,
                               seed=3)["resampled_observation"] for _ in range(2)]
    assert torch.equal(blocks[0], blocks[1])


def test_progress_bar_counts_the_rollouts_and_changes_nothing(capsys):
    data, expert, _ = _clean_expert_data(lag=2)
    kwargs = dict(num_samples=3, seed=7, action_model="policy")
    quiet = resample_from_iv(make_env("Linear", batch_size=[7]), expert, data.clone(), **kwargs)
    assert capsys.readouterr().err == ""
    shown = resample_from_iv(make_env("Linear", batch_size=[7]), expert, data.clone(), progress=True, **kwargs)
    err = capsys.readouterr().err  # 12 - 2 usable steps x 3 trajectories x 3 draws = 90 rollouts
    assert "resampling" in err and "/90" in err
    assert torch.equal(shown["resampled_observation"], quiet["resampled_observation"])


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
    data = IVFinder(lag=2)(data)
    assert torch.equal(data["iv_mask"], expected)
    out = resample_from_iv(make_env("Linear", batch_size=[64]), expert, data, seed=0)
    res = out["resampled_observation"][:, :, 0]
    assert (res[~valid] == 0).all() and (res[valid] != 0).any(-1).all()
    # an iv_mask selecting fewer steps is honoured
    data["iv_mask"][0] = False
    out = resample_from_iv(make_env("Linear", batch_size=[64]), expert, data, seed=0)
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
        action=torch.ones(1, 4, 1),
        sim_state=torch.tensor([[[0.0, 0, 0], [2.0, 0, 0], [0, 0, 0], [0, 0, 0]]], dtype=torch.float64),
        batch_size=[1, 4],
    )
    data = IVFinder(lag=2)(data)
    step_one = TensorDictModule(lambda obs: torch.ones_like(obs), in_keys=["observation"], out_keys=["action"])
    for model in ("policy", "residual_blocks"):  # the residuals a - pi(s) are zero here
        out = resample_from_iv(_CounterEnv(), step_one, data.clone(), num_samples=1, action_model=model,
                               simulator_noise="recorded")
        res = out["resampled_observation"][0, :, 0, 0]
        # t=2 rolls from x=0: 0 -> 1 -> 2; t=3 rolls from x=2: 2 -> 3 (terminal) -> frozen at 3, not 4
        assert res.tolist() == [0.0, 0.0, 2.0, 3.0]


# ------------------------------------------------------------------ the lag comes from iv_lag
def test_the_lag_is_read_from_iv_lag_and_the_lag_argument_is_deprecated():
    data, expert, _ = _clean_expert_data()
    env = make_env("Linear", batch_size=[8])
    with pytest.raises(ValueError, match="IVFinder"):
        resample_from_iv(env, expert, data.clone())
    with pytest.warns(FutureWarning, match="deprecated"):
        legacy = resample_from_iv(env, expert, data.clone(), 2, seed=0)
    annotated = IVFinder(lag=2)(data.clone())
    new = resample_from_iv(env, expert, annotated, seed=0)
    assert torch.equal(new["resampled_observation"], legacy["resampled_observation"])
    with pytest.warns(FutureWarning), pytest.raises(ValueError, match="iv_lag 2 but lag=1"):
        resample_from_iv(env, expert, annotated, 1)


def test_input_validation():
    data, expert, _ = _clean_expert_data()
    env = make_env("Linear", batch_size=[8])
    annotated = IVFinder(lag=1)(data.clone())
    with pytest.raises(ValueError, match="num_samples"):
        resample_from_iv(env, expert, annotated, num_samples=0)
    with pytest.raises(ValueError, match="action_model"):
        resample_from_iv(env, expert, annotated, action_model="gaussian")
    with pytest.raises(ValueError, match="simulator_noise"):
        resample_from_iv(env, expert, annotated, simulator_noise="new")
    with pytest.raises(ValueError, match="residual blocks"):
        resample_from_iv(env, expert, annotated, action_model="policy", simulator_noise="block")
    with pytest.raises(ValueError, match="no 'sim_state'"):
        resample_from_iv(env, expert, annotated.exclude("sim_state"))
    with pytest.raises(ValueError, match=r"\[N, T\]"):
        resample_from_iv(env, expert, annotated.reshape(-1))
    with pytest.raises(ValueError, match="demonstrated actions"):
        resample_from_iv(env, expert, annotated.exclude("action"))
    mixed = annotated.clone()
    mixed["iv_lag"][0] = 2
    with pytest.raises(ValueError, match="one lag"):
        resample_from_iv(env, expert, mixed)
    bad_mask = annotated.clone()
    bad_mask["iv_mask"][:, 0] = True
    with pytest.raises(ValueError, match="does not match lag=1"):
        resample_from_iv(env, expert, bad_mask)
    crossing = IVFinder(lag=2)(data.clone())
    crossing[("collector", "traj_ids")] = torch.zeros(3, 12, dtype=torch.int64)
    crossing[("collector", "traj_ids")][:, 6:] = 1  # two trajectories in one row
    with pytest.raises(ValueError, match="trajectory boundary"):
        resample_from_iv(env, expert, crossing)
    with pytest.raises(ValueError, match="cannot be restored"):
        resample_from_iv(PendulumEnv(), expert, annotated, action_model="policy")
    with pytest.raises(ValueError, match="noise_entries"):
        resample_from_iv(env, expert, annotated, noise_entries=9)


# ------------------------------------------------------------------ memory-bounded batches
def test_rollout_batches_are_sized_from_the_memory_budget():
    hc = RolloutEnvFactory("HalfCheetahBullet")
    per_env = ROLLOUT_ENV_FOOTPRINT_MB["HalfCheetahBullet"]
    assert rollout_batch_size(hc, memory_budget_mb=10 * per_env) == 10
    assert rollout_batch_size(hc, memory_budget_mb=1e6) == hc.max_batch  # capped where throughput stops growing
    assert rollout_batch_size(hc, memory_budget_mb=1e6, num_rollouts=5) == 5
    assert rollout_batch_size(RolloutEnvFactory("Linear"), memory_budget_mb=1024) == 4096  # vectorised: cheap rows
    with pytest.raises(ValueError, match="Unknown env"):
        RolloutEnvFactory("Pong")
    with pytest.raises(ValueError, match="memory_budget_mb"):
        rollout_batch_size(hc, memory_budget_mb=0)

    data, expert, _ = _clean_expert_data(lag=1)  # 33 usable steps x 2 samples = 66 rollouts
    built = []

    class Factory:
        footprint_mb, max_batch = 4.0, 64

        def __call__(self, batch):
            built.append(batch)
            return make_env("Linear", batch_size=[batch])

    resample_from_iv(Factory(), expert, data.clone(), seed=0, memory_budget_mb=40.0)  # 40 / 4 = 10 sub-envs
    resample_from_iv(Factory(), expert, data.clone(), seed=0, memory_budget_mb=40.0, batch_size=1024)  # lowered
    resample_from_iv(Factory(), expert, data.clone(), seed=0, batch_size=8)  # within the default budget: kept
    resample_from_iv(Factory(), expert, data.clone(), seed=0)  # capped by max_batch, then by the 66 rollouts
    assert built == [10, 10, 8, 64]


def test_draws_differ_on_a_bullet_env():
    """The issue's case: pybullet has no in-step randomness, so BC rollouts alone give S identical draws."""
    data = collect_demonstrations("HalfCheetahBullet", load_expert("HalfCheetahBullet"), 2, max_steps=8, seed=0,
                                  confounding=dict(duration=3, distribution="normal", scale=0.5))
    annotated = IVFinder(lag=2)(data)
    policy = load_expert("HalfCheetahBullet")  # any deterministic rollout policy
    factory = RolloutEnvFactory("HalfCheetahBullet")
    blocks = resample_from_iv(factory, policy, annotated.clone(), num_samples=2, seed=0, batch_size=4)
    alone = resample_from_iv(factory, policy, annotated.clone(), num_samples=2, seed=0, batch_size=4,
                             action_model="policy")
    valid = annotated["iv_mask"]
    draws, same = blocks["resampled_observation"][valid], alone["resampled_observation"][valid]
    assert (draws[:, 0] != draws[:, 1]).any(-1).all()
    assert torch.equal(same[:, 0], same[:, 1])


def test_the_batched_rollout_env_gives_the_rollouts_of_a_serial_env():
    """RolloutEnvFactory steps its copies in one BatchedSimStateEnv: the same draws as a SerialEnv, faster."""
    data = collect_demonstrations("LunarLanderContinuous", load_expert("LunarLanderContinuous"), 2, max_steps=12,
                                  seed=3, confounding=dict(duration=3, distribution="normal", scale=0.2))
    annotated = IVFinder(lag=2)(data)
    policy = load_expert("LunarLanderContinuous")
    factory = RolloutEnvFactory("LunarLanderContinuous")
    assert type(factory(3)).__name__ == "BatchedSimStateEnv"
    batched = resample_from_iv(factory, policy, annotated.clone(), num_samples=3, seed=1, batch_size=4)
    serial = resample_from_iv(SerialEnv(4, partial(make_env, "LunarLanderContinuous")), policy, annotated.clone(),
                              num_samples=3, seed=1)
    assert torch.equal(batched["resampled_observation"], serial["resampled_observation"])
    assert batched["resampled_observation"][annotated["iv_mask"]].abs().sum() > 0
