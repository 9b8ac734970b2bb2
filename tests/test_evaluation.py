"""evaluate_policy: action errors against the clean expert, returns and their normalisation."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn

import c2l_rl.evaluation
from c2l_rl import evaluate_policy, load_expert, make_env
from c2l_rl.envs import seeded_episodes
from c2l_rl.envs.seeded_episodes import play_episodes, sequential_episodes
from c2l_rl.evaluation import PolicyEvaluation

CONFOUNDING = dict(duration=3, distribution="laplace", scale=0.3)


def _scaled_expert(factor: float) -> TensorDictModule:
    gain = load_expert("Linear").module.gain
    lin = nn.Linear(3, 2, bias=False)
    with torch.no_grad():
        lin.weight.copy_(-factor * gain)
    return TensorDictModule(lin, in_keys=["observation"], out_keys=["action"])


def test_the_expert_scores_zero_error_and_normalised_return_one():
    expert = load_expert("Linear")
    result = evaluate_policy(expert, "Linear", expert=expert, episodes=3, seed=0, max_steps=30,
                             confounding=CONFOUNDING)
    assert result.mse_clean == 0.0 and result.mse_confounded == 0.0
    assert result.trajectory_error_clean == 0.0 and result.trajectory_error_confounded == 0.0
    assert result.J == result.J_expert and result.J_normalized == 1.0
    assert result.reference == "measured" and result.J_random < result.J_expert


def test_action_errors_match_a_direct_computation_on_seeded_expert_rollouts():
    expert = load_expert("Linear")
    policy = _scaled_expert(1.2)
    episodes, seed, max_steps = 3, 5, 25
    result = evaluate_policy(policy, "Linear", expert=expert, episodes=episodes, seed=seed, max_steps=max_steps)
    gain = expert.module.gain
    sq, steps, frob = 0.0, 0, []
    for i in range(episodes):  # episode i is seeded with seed + i
        env = make_env("Linear", seed=seed + i, max_steps=max_steps)
        obs = env.rollout(max_steps, expert)["observation"].double()
        err = ((0.2 * obs @ gain.double().T) ** 2).sum()
        sq, steps = sq + float(err), steps + obs.shape[0]
        frob.append(math.sqrt(float(err)))
    assert result.mse_clean == pytest.approx(sq / steps, rel=1e-5)
    assert result.trajectory_error_clean == pytest.approx(sum(frob) / episodes, rel=1e-5)
    assert result.mse_confounded is None and result.trajectory_error_confounded is None
    # the LQR gain is optimal: a detuned gain earns less on the same seeded episodes
    assert result.J < result.J_expert and result.J_normalized < 1.0


def test_confounded_rollouts_visit_other_states():
    expert = load_expert("Linear")
    result = evaluate_policy(_scaled_expert(1.2), "Linear", expert=expert, episodes=3, seed=0, max_steps=30,
                             confounding=CONFOUNDING)
    # the confounders excite the system: larger states, larger action errors of a detuned gain
    assert result.mse_confounded > 2 * result.mse_clean
    assert result.trajectory_error_confounded > result.trajectory_error_clean


def test_seeded_and_reproducible():
    expert = load_expert("Linear")
    kwargs = dict(expert=expert, episodes=2, max_steps=20, confounding=CONFOUNDING)
    a = evaluate_policy(_scaled_expert(0.8), "Linear", seed=1, **kwargs)
    b = evaluate_policy(_scaled_expert(0.8), "Linear", seed=1, **kwargs)
    c = evaluate_policy(_scaled_expert(0.8), "Linear", seed=2, **kwargs)
    assert a == b
    assert a.mse_clean != c.mse_clean and a.J != c.J


def test_expert_record_is_used_when_it_matches_the_evaluation(monkeypatch):
    record = {"J_expert": {"mean": -10.0, "max_steps": 20}, "J_random": {"mean": -110.0, "max_steps": 20}}
    monkeypatch.setattr(c2l_rl.evaluation, "expert_record", lambda name: record)
    expert = load_expert("Linear")
    result = evaluate_policy(expert, "Linear", expert=expert, episodes=2, seed=0, max_steps=20)
    assert result.reference == "expert record"
    assert (result.J_expert, result.J_random) == (-10.0, -110.0)
    assert result.J_normalized == pytest.approx((result.J + 110.0) / 100.0)
    # a record measured with another episode length is not comparable: measured instead
    other = evaluate_policy(expert, "Linear", expert=expert, episodes=2, seed=0, max_steps=15)
    assert other.reference == "measured" and other.J_normalized == 1.0


def test_defaults_repr_and_dict():
    result = evaluate_policy(load_expert("Linear"), "Linear", expert=None, episodes=1, seed=0, max_steps=10,
                             env_kwargs=dict(noise_scale=0.05))
    assert isinstance(result, PolicyEvaluation) and result.mse_clean == 0.0
    text = repr(result)
    assert "action MSE vs expert" in text and "normalised" in text and "n/a" in text
    d = result.as_dict()
    assert d["env_name"] == "Linear" and d["max_steps"] == 10 and set(d) >= {"J", "J_normalized", "mse_clean"}


def test_input_validation():
    expert = load_expert("Linear")
    with pytest.raises(ValueError, match="episodes"):
        evaluate_policy(expert, "Linear", expert=expert, episodes=0, seed=0)
    with pytest.raises(ValueError, match="seed"):
        evaluate_policy(expert, "Linear", expert=expert, episodes=1, seed=-1)
    with pytest.raises(ValueError, match="Unknown env"):
        evaluate_policy(expert, "CartPole", expert=expert, episodes=1, seed=0)
    wrong = TensorDictModule(nn.Linear(3, 1), in_keys=["observation"], out_keys=["action"])
    with pytest.raises(ValueError, match="expert's"):
        evaluate_policy(wrong, "Linear", expert=expert, episodes=1, seed=0, max_steps=5)


def test_a_shared_expert_reference_gives_the_same_numbers_on_a_gym_env():
    expert = load_expert("LunarLanderContinuous")
    setting = dict(episodes=2, seed=3, max_steps=40, confounding=CONFOUNDING)
    ref = c2l_rl.evaluation.expert_reference("LunarLanderContinuous", expert=expert, **setting)
    policies = [expert, TensorDictModule(lambda obs: 0.5 * torch.tanh(obs[..., :2]), ["observation"], ["action"])]
    for policy in policies:
        fresh = evaluate_policy(policy, "LunarLanderContinuous", expert=expert, **setting)
        shared = evaluate_policy(policy, "LunarLanderContinuous", expert=expert, reference=ref, **setting)
        assert shared.as_dict() == fresh.as_dict()
    assert shared.mse_clean > 0 and shared.mse_confounded > 0


def test_gym_evaluation_does_not_depend_on_the_thread_count():
    # five episodes play as one batch of five, whose matmul rounds differently with 1 and 2 threads
    expert = load_expert("LunarLanderContinuous")
    setting = dict(expert=expert, episodes=5, seed=11, max_steps=120, confounding=CONFOUNDING)
    caller = torch.get_num_threads()
    try:
        results = []
        for threads in (1, 2):
            torch.set_num_threads(threads)
            results.append(evaluate_policy(expert, "LunarLanderContinuous", **setting).as_dict())
    finally:
        torch.set_num_threads(caller)
    assert results[0] == results[1]


def test_a_reference_for_another_setting_is_refused():
    expert = load_expert("Linear")
    ref = c2l_rl.evaluation.expert_reference("Linear", expert=expert, episodes=2, seed=0, max_steps=20)
    with pytest.raises(ValueError, match="seed is 0 there, 1 here"):
        evaluate_policy(expert, "Linear", expert=expert, episodes=2, seed=1, max_steps=20, reference=ref)
    with pytest.raises(ValueError, match="confounding"):
        evaluate_policy(expert, "Linear", expert=expert, episodes=2, seed=0, max_steps=20, reference=ref,
                        confounding=CONFOUNDING)
    with pytest.raises(ValueError, match="ExpertReference"):
        evaluate_policy(expert, "Linear", expert=expert, episodes=2, seed=0, max_steps=20, reference={})


def test_gym_episodes_are_batched_and_start_where_single_seeded_envs_start(monkeypatch):
    """Episode i of a batched evaluation starts from the episode of make_env(seed=seed + i) and ends at its
    own first done (the batched rollout resets finished copies and goes on: those steps are cut)."""
    monkeypatch.setattr(seeded_episodes, "EPISODE_BATCH", 2)  # 3 episodes: a batch of 2, then 1
    runs = play_episodes("LunarLanderContinuous", None, episodes=3, seed=7, max_steps=300)  # random: they crash
    single = sequential_episodes("LunarLanderContinuous", None, episodes=3, seed=7, max_steps=300)
    assert len(runs) == 3
    for run, alone in zip(runs, single):
        assert torch.equal(run["observation"][0], alone["observation"][0])
        done = run["next", "done"].flatten()
        assert bool(done[-1]) and not bool(done[:-1].any())
        assert run["step_count"][0].item() == 0 and run.shape[0] < 300
    expert = load_expert("LunarLanderContinuous")
    policy_runs = play_episodes("LunarLanderContinuous", expert, episodes=2, seed=7, max_steps=40)
    alone = sequential_episodes("LunarLanderContinuous", expert, episodes=2, seed=7, max_steps=40)
    for run, one in zip(policy_runs, alone):  # same dynamics; the batched matmul differs in the last bits only
        torch.testing.assert_close(run["observation"], one["observation"], atol=1e-3, rtol=0)


def test_worker_processes_play_the_same_episodes_as_one_process(monkeypatch):
    """workers=2 plays batches of clean episodes in a ParallelEnv: the same seeded episodes, cut at their own ends,
    in episode order; a last batch of another size runs in a round of its own. Confounded episodes stay in this
    process (ConfoundingNoise lives on the outer env), so they are the same too."""
    monkeypatch.setattr(seeded_episodes, "EPISODE_BATCH", 2)  # 5 episodes: a round of 2 + 2 in two workers, then 1
    expert = load_expert("LunarLanderContinuous")
    for confounding in (None, CONFOUNDING):
        kwargs = dict(episodes=5, seed=3, max_steps=60, confounding=confounding)
        here = play_episodes("LunarLanderContinuous", expert, **kwargs)
        there = play_episodes("LunarLanderContinuous", expert, workers=2, **kwargs)
        assert [r.shape for r in there] == [r.shape for r in here]
        for a, b in zip(here, there):
            torch.testing.assert_close(a["observation"], b["observation"], atol=1e-3, rtol=0)
            torch.testing.assert_close(a["action"], b["action"], atol=1e-3, rtol=0)
    with pytest.raises(ValueError, match="workers"):
        play_episodes("LunarLanderContinuous", expert, episodes=1, seed=0, workers=0)


@pytest.mark.parametrize("env_name", ["Linear", "LunarLanderContinuous"])  # the sequential and the batched path
def test_progress_bar_shows_the_evaluation_and_changes_nothing(capsys, env_name):
    expert = load_expert(env_name)
    kwargs = dict(expert=expert, episodes=2, seed=0, max_steps=20)
    quiet = evaluate_policy(expert, env_name, **kwargs)
    assert "evaluation" not in capsys.readouterr().err
    shown = evaluate_policy(expert, env_name, progress=True, **kwargs)
    assert "evaluation" in capsys.readouterr().err
    assert shown.as_dict() == quiet.as_dict()


def test_an_expert_that_reads_the_observed_confounder_dml_ils_halfcheetah():
    """DML-IL's expert reads ``observed_confounder`` beside the observation; the imitator only the observation."""
    pytest.importorskip("mujoco")
    from c2l_rl.experts import build_actor_mlp, expert_actor

    torch.manual_seed(0)
    arch = dict(obs_dim=19, action_dim=6, hidden_sizes=[16], activation="relu", action_low=[-1.0] * 6,
                action_high=[1.0] * 6, in_keys=["observation", "observed_confounder"])
    expert = expert_actor(arch, build_actor_mlp(19, 6, [16]).state_dict())
    imitator = TensorDictModule(nn.Sequential(nn.Linear(18, 6), nn.Tanh()), in_keys=["observation"],
                                out_keys=["action"])
    k = 3  # DML-IL's u^e with horizon k: 15 u^e on the action, u^e on obs[1:]
    confounding = dict(duration=k, weights=[k ** -0.5] * k, scale=0.15, observation_scale=1 / 15,
                       observation_dims=list(range(1, 18)))
    options = dict(expert=expert, episodes=2, seed=0, max_steps=15, confounding=confounding)
    own = evaluate_policy(expert, "DMLILHalfCheetah", **options)
    assert own.mse_clean == 0.0 and own.mse_confounded == 0.0 and own.J_normalized == 1.0
    assert own.reference == "measured"  # no shipped record yet: J_expert and J_random measured on the same seeds
    result = evaluate_policy(imitator, "DMLILHalfCheetah", **options)
    assert result.mse_clean > 0 and result.mse_confounded > 0 and math.isfinite(result.J_normalized)
    assert (result.J_expert, result.J_random) == (own.J_expert, own.J_random)
