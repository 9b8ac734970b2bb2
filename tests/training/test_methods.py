"""train_policy: every method, the config defaults, warm starts, held-out selection and extension."""
from __future__ import annotations

import pytest
import torch

from c2l_rl import IVFinder, collect_demonstrations, load_expert, make_env, resample_from_iv
from c2l_rl.envs.rollout import RolloutEnvFactory
from c2l_rl.training.config import Stage2Config
from c2l_rl.training.convergence import MomentViolation, split_trajectories
from c2l_rl.training.ensemble import train_policies
from c2l_rl.training.loop import frozen_copy
from c2l_rl.training.methods import (
    METHODS,
    lag_source,
    linear_gain_error,
    method_lag,
    register_method,
    train_policy,
)
from c2l_rl.training.networks import make_actor

CONFOUNDING = dict(duration=3, distribution="laplace", scale=0.2, weights=(1.0, 0.5, 2.0))


@pytest.fixture(scope="module")
def linear_data():
    n, t = 32, 60
    env = make_env("Linear", batch_size=[n], max_steps=t, system_seed=1)
    data = collect_demonstrations(env, load_expert("Linear", system_seed=1), n, max_steps=t, seed=0,
                                  frames_per_batch=n * t, confounding=CONFOUNDING)
    return data, load_expert("Linear", system_seed=1).module.gain


def _cfg(**minimax):
    return {"train": {"steps": 1500, "batch_size": 256, "lr": 3e-3, "log_every": 100},
            "minimax": {"lr": 3e-3, "betas": [0.0, 0.99], "lr_schedule": "linear", **minimax},
            "resampling": {"num_samples": 2}}


@pytest.fixture(scope="module")
def bc(linear_data):
    data, _ = linear_data
    actor, _ = train_policy("bc", data, lag=None, env_name="Linear", cfg=_cfg(), seed=0,
                            env_kwargs={"system_seed": 1}, progress=False)
    return actor


@pytest.mark.slow
def test_iv_methods_beat_bc_on_the_gain_and_lag_one_baselines_do_not(linear_data, bc):
    data, gain = linear_data
    errors = {"bc": linear_gain_error(bc, gain)}
    for method in ("c2l_star", "c2l", "residuil", "doubil"):
        actor, log = train_policy(method, data, lag=2, env_name="Linear", cfg=_cfg(), seed=0,
                                  env_kwargs={"system_seed": 1}, bc_policy=bc, progress=False)
        errors[method] = linear_gain_error(actor, gain)
        assert log.steps == 1500
    assert errors["bc"] > 0.25, errors  # measured 0.34
    assert errors["c2l_star"] < 0.5 * errors["bc"] and errors["c2l"] < 0.5 * errors["bc"], errors
    assert errors["residuil"] > 0.6 * errors["bc"] and errors["doubil"] > 0.6 * errors["bc"], errors


def test_warm_start_starts_the_game_from_bc(linear_data, bc):
    data, _ = linear_data
    frozen = _cfg(lr=0.0, steps=3)  # lr 0: the actor stays where it starts
    actor, _ = train_policy("c2l_star", data, lag=2, env_name="Linear", cfg=frozen, seed=0, bc_policy=bc,
                            progress=False)
    assert all(torch.equal(a, b) for a, b in zip(actor.state_dict().values(), bc.state_dict().values()))
    # without a BC policy of the same architecture, one is trained with the same seed: bc's weights again
    trained, _ = train_policy("c2l_star", data, lag=2, env_name="Linear", cfg=frozen, seed=0, progress=False)
    assert all(torch.allclose(a, b) for a, b in zip(trained.state_dict().values(), bc.state_dict().values()))
    cold, _ = train_policy("c2l_star", data, lag=2, env_name="Linear", cfg=_cfg(lr=0.0, steps=3, warm_start=False),
                           seed=0, bc_policy=bc, progress=False)
    assert not torch.allclose(cold.module.weight, bc.module.weight)


def test_adversary_weight_decay_is_the_adversarys_own(linear_data, bc):
    data, _ = linear_data

    def actor_weights(**minimax):
        cfg = _cfg(steps=200, weight_decay=0.05, **minimax)
        actor, _ = train_policy("c2l_star", data, lag=2, env_name="Linear", cfg=cfg, seed=0, bc_policy=bc,
                                progress=False)
        return actor.module.weight.detach().clone()

    shared = actor_weights()
    # None (the default) means the actor's weight decay; spelling it out is the same game
    assert torch.equal(actor_weights(adversary_weight_decay=0.05), shared)
    # an unregularised adversary plays another game, so the actor ends elsewhere
    assert not torch.allclose(actor_weights(adversary_weight_decay=0.0), shared)
    with pytest.raises(ValueError, match="adversary_weight_decay"):
        actor_weights(adversary_weight_decay=-1.0)


def test_state_action_adversary_and_heldout_selection(linear_data, bc):
    data, gain = linear_data
    cfg = _cfg(adversary_instrument="state_action", holdout_fraction=0.25, eval_every=250, select="best")
    actor, log = train_policy("c2l_star", data, lag=2, env_name="Linear", cfg=cfg, seed=0, bc_policy=bc,
                              progress=False)
    assert log.history["monitor_step"] == list(range(250, 1501, 250))
    assert log.best_step == log.history["monitor_step"][int(torch.tensor(log.history["monitor"]).argmin())]
    # the game with the state-action adversary improves on BC (the last iterate; the best checkpoint by a
    # criterion measured on 8 held-out trajectories can be an early, BC-like one)
    cfg["minimax"]["select"] = "last"
    last, _ = train_policy("c2l_star", data, lag=2, env_name="Linear", cfg=cfg, seed=0, bc_policy=bc, progress=False)
    assert linear_gain_error(last, gain) < 0.75 * linear_gain_error(bc, gain)  # measured 0.57 x BC
    # the kept weights are the best checkpoint's: re-measuring it gives the best value
    _, held = split_trajectories(data, 0.25, seed=0)
    value = MomentViolation(held, lag=2, instrument="state_action", seed=0)(actor)
    assert value == pytest.approx(min(log.history["monitor"]), rel=1e-6)


def test_methods_registry_dispatch_and_lags():
    assert set(METHODS) >= {"bc", "doubil", "residuil", "c2l", "c2l_star"}
    assert method_lag("doubil", 5) == 1 and method_lag("c2l", 3) == 3 and method_lag("bc", None) is None
    with pytest.raises(ValueError, match="Stage I rejected"):
        method_lag("c2l_star", None)
    with pytest.raises(ValueError, match="oracle: it needs the true lag"):
        method_lag("dml_il_true", None)
    assert [lag_source(m) for m in ("bc", "doubil", "dml_il", "dml_il_true")] == ["none", "one", "stage1", "true"]
    assert method_lag("dml_il_true", 2) == 2
    with pytest.raises(ValueError, match="lag must be one of"):
        register_method("toy_bad", lambda ctx: None, lag="sometimes")
    with pytest.raises(ValueError, match="Unknown method"):
        train_policy("gail", None, lag=1, env_name="Linear", cfg={}, seed=0)
    calls = []

    def trainer(ctx):
        calls.append((ctx.method, ctx.lag, ctx.cfg["train"]["steps"]))
        return make_actor(ctx.obs_dim, ctx.action_dim, ctx.cfg["actor"]), None

    register_method("toy_iv", trainer, lag="stage1")
    try:
        with pytest.raises(ValueError, match="already registered"):
            register_method("toy_iv", trainer)
        data = make_env("Linear", seed=0).rollout(5).unsqueeze(0)
        train_policy("toy_iv", data, lag=4, env_name="Linear", cfg={"train": {"steps": 7}}, seed=0)
        assert calls == [("toy_iv", 4, 7)]
    finally:
        METHODS.pop("toy_iv")


def test_resampling_estimator_auto_rule():
    from c2l_rl.training.methods import resampling_estimator

    assert resampling_estimator("auto", []) == "double_sample"
    assert resampling_estimator("auto", [256, 256]) == "sample_mean"
    with pytest.raises(ValueError, match="resampling.estimator must be"):
        resampling_estimator("median", [])


def test_presampled_demonstrations_are_trained_on_as_they_are(linear_data, bc):
    """Demonstrations that already hold resample_from_iv's draws train C2L without rollouts or a BC policy (one
    resample, several policies; the oracle resampler uses it), as well as the resampling train_policy does itself
    (the actor's initial draw differs: the rollouts no longer precede it), alone or in an ensemble; draws for another
    lag are refused."""
    data, gain = linear_data
    kwargs = dict(env_name="Linear", cfg=_cfg(), seed=3, env_kwargs={"system_seed": 1}, progress=False)
    itself, _ = train_policy("c2l", data, lag=2, bc_policy=bc, **kwargs)
    cfg = Stage2Config.from_mapping(_cfg()).as_dict()["resampling"]
    draws = resample_from_iv(RolloutEnvFactory("Linear", {"system_seed": 1}), frozen_copy(bc),
                             IVFinder(lag=2)(data.clone()), num_samples=cfg["num_samples"], seed=3,
                             action_model=cfg["action_model"], conditional=cfg["conditional"])
    given, _ = train_policy("c2l", draws, lag=2, **kwargs)  # no bc_policy: none is needed
    errors = [linear_gain_error(p, gain) for p in (bc, itself, given)]
    assert errors[2] < 0.5 * errors[0] and abs(errors[2] - errors[1]) < 0.1 * errors[0], errors
    [(ensemble, _)] = train_policies("c2l", [draws], seeds=[3], lag=2,
                                     **{k: v for k, v in kwargs.items() if k != "seed"})
    for a, b in zip(given.parameters(), ensemble.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="for lag \\[2\\]"):
        train_policy("doubil", draws, lag=1, **kwargs)
