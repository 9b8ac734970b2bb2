"""Stage I (find_valid_iv): identification on the Linear env, calibration, the Gaussian lemma,
misspecification, layouts and validation."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from c2l_rl import collect_demonstrations, make_env
from c2l_rl.envs.linear import LinearSystemEnv
from c2l_rl.noise import sample_noise
from c2l_rl.stats.ab_criterion import IVSearchResult, IVVoteResult, default_alpha, find_valid_iv


def linear_tcn(num_trajectories, steps, duration, distribution, *, seed, scale=0.5, state_noise=0.1,
               state_noise_distribution="normal", policy=None):
    """Fast numpy k-TCN demonstrations of the Linear env's system ([N, T] layout, no env overhead).

    ``a_t = pi(s_t) + scale * sum_{j<d} u_{t-j}``, ``s_{t+1} = A s_t + B a_t + e_t``; ``pi`` is the
    LQR expert unless ``policy`` (numpy ``[N, ds] -> [N, da]``) is given.
    """
    env = LinearSystemEnv(seed=0)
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
    done = torch.zeros(N, T, 1, dtype=torch.bool)
    done[:, -1] = True
    return TensorDict(
        {
            "observation": torch.tensor(obs, dtype=torch.float32),
            "action": torch.tensor(act, dtype=torch.float32),
            ("next", "done"): done,
            ("collector", "mask"): torch.ones(N, T, dtype=torch.bool),
            ("collector", "traj_ids"): torch.arange(N)[:, None].expand(N, T).clone(),
        },
        batch_size=[N, T],
    )


# ------------------------------------------------------------------ identification (real pipeline)
@pytest.mark.parametrize(
    "duration, distribution",
    [(2, "uniform"), (3, "gamma"), (4, "exponential"), (5, "beta"), (6, "student_t"), (7, "laplace")],
)
def test_finds_d_minus_1_on_the_confounded_linear_env(duration, distribution):
    """A seeded subset of the requirement grid (benchmarks/bench_stage1.py accuracy runs all of it)."""
    seed = 10 * duration
    env = make_env("Linear", batch_size=(20,), max_steps=500, seed=seed)
    data = collect_demonstrations(env, env.base_env.expert_policy(), 20, max_steps=500, seed=seed,
                                  confounding=dict(duration=duration, distribution=distribution, scale=0.5))
    result = find_valid_iv(data, max_lag=duration + 1, seed=seed)
    assert result.lag == duration - 1, result.table()
    assert all(p <= result.alpha for p in result.p_values[: duration - 2])


# ------------------------------------------------------------------ calibration
def test_block_null_holds_its_level_at_valid_lags_where_the_iid_null_does_not():
    p_block, p_iid = [], []
    for i in range(16):
        d = 3 if i % 2 else 6
        data = linear_tcn(10, 400, d, ("uniform", "laplace")[i % 2], seed=100 + i)
        for null, out in (("block", p_block), ("iid", p_iid)):
            res = find_valid_iv(data, max_lag=d, seed=i, hsic={"null": null})
            out += [t.hsic_p_value for t in res.tests[d - 2:]]  # lags d-1 and d: valid
    p_block, p_iid = np.array(p_block), np.array(p_iid)
    assert p_block.size == 32
    assert np.mean(p_block <= 0.05) <= 0.125  # nominal 0.05 (measured 0.015 on 270 Linear-env tests)
    assert np.mean(p_iid <= 0.05) >= 0.25  # serial dependence: the i.i.d. null is far too liberal


def test_gaussian_confounding_defeats_the_single_state_criterion_lemma_1():
    """With all-Gaussian noise the residual of an invalid lag is uncorrelated with s_{t-k} and jointly
    Gaussian with it, hence independent: invalid and valid lags look alike. Non-Gaussian confounders
    (here exponential) make the invalid lag detectable by the same test."""
    rejected_gauss, rejected_exp, rejected_valid = 0, 0, 0
    for i in range(8):
        gauss = linear_tcn(20, 500, 3, "normal", seed=200 + i)
        res = find_valid_iv(gauss, max_lag=2, instrument="state", alpha=0.05, seed=i)
        rejected_gauss += res.tests[0].reject  # lag 1: invalid
        rejected_valid += res.tests[1].reject  # lag 2: valid
        expo = linear_tcn(20, 500, 3, "exponential", seed=300 + i)
        rejected_exp += find_valid_iv(expo, max_lag=2, instrument="state", alpha=0.05, seed=i).tests[0].reject
    assert rejected_gauss <= 2 and rejected_valid <= 2  # both at the nominal 5% (0.4 expected of 8)
    assert rejected_exp == 8


def test_past_action_instrument_identifies_even_gaussian_confounding():
    """(s_{t-k}, a_{t-k-1}) over-identifies the IV regression: invalid lags violate E[z R] = 0 in the
    second moments already, which the moment test detects whatever the noise distribution."""
    for i in range(3):
        data = linear_tcn(20, 500, 3, "normal", seed=400 + i)
        result = find_valid_iv(data, max_lag=4, seed=i)
        assert result.lag == 2, result.table()
        assert result.tests[0].moment_p_value < 1e-6


# ------------------------------------------------------------------ misspecification
def _smooth_nonlinear_policy():
    K = LinearSystemEnv(seed=0).expert_gain.double().numpy()
    M = np.random.default_rng(0).standard_normal((3, 2)) * 1.5 / (3.5 * math.sqrt(3))
    return lambda s: -s @ K.T + np.tanh(s @ M)


def test_misspecified_linear_l_rejects_every_lag_and_the_sieve_recovers():
    data = linear_tcn(20, 1000, 3, "laplace", seed=7, policy=_smooth_nonlinear_policy())
    with pytest.warns(UserWarning, match="every lag 1..4 was rejected"):
        linear = find_valid_iv(data, max_lag=4, seed=0)
    assert linear.lag is None
    nonlinear = find_valid_iv(data, max_lag=4, regression="nonlinear", seed=0)
    assert nonlinear.test == "hsic"
    assert nonlinear.lag == 2, nonlinear.table()


# ------------------------------------------------------------------ layouts, reproducibility, result
def test_flat_layout_and_split_episodes_give_identical_results():
    data = linear_tcn(6, 300, 3, "laplace", seed=1)
    base = find_valid_iv(data, max_lag=3, seed=0)
    time_major = torch.arange(1800).reshape(6, 300).T.reshape(-1)  # trajectories interleaved step by step
    flat = data.reshape(-1)[time_major]
    assert find_valid_iv(flat, max_lag=3, seed=0).p_values == base.p_values
    # the same episodes laid out two per row, separated by done, and padded
    rows = torch.zeros(3, 700, dtype=torch.long)
    mask = torch.zeros(3, 700, dtype=torch.bool)
    for r in range(3):
        rows[r, :600] = torch.arange(600) + 600 * r
        mask[r, :600] = True
    packed = data.reshape(-1)[rows.reshape(-1)].reshape(3, 700)
    packed["collector", "mask"] = mask
    assert find_valid_iv(packed, max_lag=3, seed=0).p_values == base.p_values


def test_pairs_never_cross_an_episode_end():
    """Glueing two episodes into one row without a done flag changes the pairs; with it, it does not."""
    data = linear_tcn(4, 300, 2, "laplace", seed=2)
    base = find_valid_iv(data, max_lag=2, seed=0)
    glued = data.reshape(2, 600).clone()
    assert find_valid_iv(glued, max_lag=2, seed=0).p_values == base.p_values  # done at t = 299 splits
    glued["next", "done"][:] = False
    glued["next", "done"][:, -1] = True
    assert find_valid_iv(glued, max_lag=2, seed=0).num_pairs[0] == base.num_pairs[0] + 2 * 2


def test_reproducible_with_a_seed():
    data = linear_tcn(8, 300, 3, "gamma", seed=3)
    a = find_valid_iv(data, max_lag=3, seed=5)
    b = find_valid_iv(data, max_lag=3, seed=5)
    c = find_valid_iv(data, max_lag=3, seed=6)
    assert a.p_values == b.p_values and a.statistics == b.statistics
    assert a.statistics != c.statistics


def test_result_fields_table_and_default_alpha():
    data = linear_tcn(10, 400, 3, "laplace", seed=4)
    result = find_valid_iv(data, max_lag=4, seed=0)
    assert isinstance(result, IVSearchResult)
    assert result.lags == [1, 2, 3, 4]
    assert result.num_pairs == [10 * (400 - k - 1) for k in range(1, 5)]
    assert result.alpha == default_alpha(result.num_pairs[0]) == pytest.approx(10 / 3980)
    assert len(result.statistics) == len(result.p_values) == 4
    assert all(t.moment_df > 0 and t.num_blocks >= 10 for t in result.tests)
    table = result.table()
    assert "<- instrument s_{t-2}" in table and table.count("reject") == 1
    assert repr(result).startswith("IVSearchResult(lag=2")
    assert find_valid_iv(data, max_lag=2, seed=0, alpha=0.2).alpha == 0.2


def test_every_lag_rejected_warns_and_returns_none():
    data = linear_tcn(10, 400, 5, "exponential", seed=5)  # valid lag 4 > max_lag
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = find_valid_iv(data, max_lag=2, seed=0)
    assert result.lag is None
    assert any("every lag 1..2 was rejected" in str(w.message) for w in caught)
    assert "None (every lag rejected)" in repr(result)


def test_custom_keys_and_test_options():
    data = linear_tcn(10, 400, 3, "laplace", seed=6)
    renamed = data.rename_key_("observation", "state").rename_key_("action", "commanded")
    result = find_valid_iv(renamed, max_lag=3, seed=0, keys={"observation": "state", "action": "commanded"})
    assert result.lag == 2
    keys = {"observation": "state", "action": "commanded"}
    hsic_only = find_valid_iv(renamed, max_lag=3, seed=0, test="hsic", keys=keys)
    assert all(math.isnan(t.moment_p_value) for t in hsic_only.tests)
    assert hsic_only.p_values == [t.hsic_p_value for t in hsic_only.tests]


# ------------------------------------------------------------------ validation
def _small():
    return linear_tcn(20, 60, 2, "laplace", seed=0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(max_lag=0), "max_lag must be an integer >= 1"),
        (dict(max_lag=60), "must be below the longest episode"),
        (dict(max_lag=2, alpha=1.5), "alpha must be a level"),
        (dict(max_lag=2, instrument="action"), "instrument must be one of"),
        (dict(max_lag=2, test="t"), "test must be one of"),
        (dict(max_lag=2, hsic={"kernel": 1}), "Unknown hsic options"),
        (dict(max_lag=2, hsic="gamma"), "nystrom' or 'rff'"),
        (dict(max_lag=2, regression="cubic"), "regression must be"),
        (dict(max_lag=2, block_length=0), "block_length must be an integer"),
        (dict(max_lag=58, block_length=2), "usable pairs"),
        (dict(max_lag=2, block_length=58), "blocks"),
    ],
)
def test_invalid_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        find_valid_iv(_small(), **kwargs)


def test_invalid_data_raises():
    data = _small()
    with pytest.raises(ValueError, match="needs the action"):
        find_valid_iv(data.exclude("action"), max_lag=2)
    with pytest.raises(ValueError, match="traj_ids"):
        find_valid_iv(data.reshape(-1).exclude(("collector", "traj_ids")), max_lag=2)
    bad = data.clone()
    bad["observation"][0, 3, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        find_valid_iv(bad, max_lag=2)
    with pytest.raises(ValueError, match="TensorDict"):
        find_valid_iv({"observation": torch.zeros(3)}, max_lag=1)


# ------------------------------------------------------------------ per-trajectory votes
def test_episode_votes_recover_the_lag_where_the_pooled_linear_test_rejects_everything():
    """A misspecified linear l is rejected at every lag on all pairs; on one trajectory at a time
    its (local) misspecification is below the test's resolution and the plurality is d - 1."""
    data = linear_tcn(40, 500, 3, "laplace", seed=8, policy=_smooth_nonlinear_policy())
    with pytest.warns(UserWarning, match="every lag 1..4 was rejected"):
        assert find_valid_iv(data, max_lag=4, seed=0).lag is None
    result = find_valid_iv(data, max_lag=4, aggregate="episodes", seed=0)
    assert isinstance(result, IVVoteResult)
    assert result.lag == 2, result
    assert sum(result.votes.values()) == 40 and result.skipped == 0
    assert result.votes[2] > result.votes.get(1, 0)  # the first lag each trajectory accepts
    assert result.rejection_rates[0] > 0.5 > result.rejection_rates[1]  # lag 1 invalid, lag 2 valid
    assert result.num_pairs[0] == 40 * 498  # lag 1 with a_{t-2} in the instrument: t >= 2
    assert "<- instrument s_{t-2}" in result.table() and "IVVoteResult(lag=2" in repr(result)


def test_segments_split_trajectories_and_short_ones_are_skipped():
    data = linear_tcn(4, 500, 2, "laplace", seed=3)
    result = find_valid_iv(data, max_lag=3, aggregate="episodes", segment_length=230, seed=0)
    # each trajectory: segments of 230, 230 and 40 steps; the 40-step piece has too few blocks
    assert len(result.segment_results) == 8 and result.skipped == 4
    assert result.lag == 1, result
    again = find_valid_iv(data, max_lag=3, aggregate="episodes", segment_length=230, seed=0)
    assert again.p_values == result.p_values


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(aggregate="median"), "aggregate must be one of"),
        (dict(segment_length=100), "only applies with aggregate='episodes'"),
        (dict(aggregate="episodes", segment_length=3), "segment_length must be an integer >= 4"),
        (dict(aggregate="episodes", segment_length=20), "none of the .* segments is long enough"),
        (dict(aggregate="episodes", max_rejection_share=1.0), "max_rejection_share must be in"),
        (dict(group_steps=2), "group_steps only applies with aggregate='episodes'"),
        (dict(aggregate="episodes", group_steps=0), "group_steps must be an integer >= 1"),
        (dict(aggregate="episodes", group_steps=2, segment_length=100), "not both"),
    ],
)
def test_invalid_vote_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        find_valid_iv(_small(), max_lag=2, **kwargs)


def test_a_lag_is_accepted_when_at_most_the_given_share_of_trajectories_rejects_it():
    """Linear, d = 4, 10 short trajectories: the invalid lag 2 is rejected by only some trajectories."""
    data = linear_tcn(10, 500, 4, "laplace", seed=2)
    majority = find_valid_iv(data, max_lag=5, aggregate="episodes", seed=0)
    share = majority.rejection_rates[1]
    assert 0.0 < share <= 0.5 and majority.lag == 2, majority
    strict = find_valid_iv(data, max_lag=5, aggregate="episodes", max_rejection_share=share / 2, seed=0)
    assert strict.lag == 3, strict
    assert find_valid_iv(data, max_lag=5, seed=0).lag == 3  # pooled: all 10 x 500 pairs, full power


def test_groups_pool_whole_trajectories_per_vote_and_regain_the_power_single_trajectories_lack():
    """Same data as above: one trajectory per vote accepts the weak invalid lag 2; votes over
    groups of >= 2500 steps (2 groups of 5 trajectories) have the pooled test's power: d - 1 = 3."""
    data = linear_tcn(10, 500, 4, "laplace", seed=2)
    grouped = find_valid_iv(data, max_lag=5, aggregate="episodes", group_steps=2500, seed=0)
    assert isinstance(grouped, IVVoteResult) and grouped.group_steps == 2500
    assert len(grouped.segment_results) == 2 and grouped.skipped == 0
    assert grouped.lag == 3, grouped
    pooled = find_valid_iv(data, max_lag=5, seed=0)
    assert grouped.num_pairs == pooled.num_pairs  # every lagged pair once, none across trajectories
    def group_pairs(group_steps):  # lag-1 pairs per group
        result = find_valid_iv(data, max_lag=5, aggregate="episodes", group_steps=group_steps, seed=0)
        return [r.num_pairs[0] for r in result.segment_results]

    assert group_pairs(2000) == [4 * 498, 6 * 498]  # 4 + 4 trajectories, the last 2 join the second group
    assert group_pairs(30000) == [10 * 498] and group_pairs(1) == [498] * 10
    assert "group_steps=2500" in repr(grouped)
