"""ResamplingIVLoss (C2L, DoubIL): values, masking, keys, reductions, and the double-sample estimator."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from c2l_rl import ResamplingIVLoss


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


def test_reductions_sum_and_none_agree_with_mean():
    actor = _actor()
    data = _loss_batch()
    valid = data["iv_mask"] & data["collector", "mask"]
    for double in (False, True):
        mean = ResamplingIVLoss(actor, double_sample=double)(data)["loss_actor"]
        total = ResamplingIVLoss(actor, double_sample=double, reduction="sum")(data)["loss_actor"]
        none = ResamplingIVLoss(actor, double_sample=double, reduction="none")(data)["loss_actor"]
        torch.testing.assert_close(total, mean * int(valid.sum()) * 2)
        assert none.shape == (*data.shape, 2) and (none[~valid] == 0).all()
        torch.testing.assert_close(none[valid].mean(), mean)
    with pytest.raises(ValueError, match="reduction must be one of"):
        ResamplingIVLoss(actor, reduction="mean_over_steps")


def test_multi_key_actor_gets_the_resampled_states_and_its_other_inputs_per_sample():
    """BCLoss-style call: the actor reads a view of the data whose state entry is the resampled one."""
    torch.manual_seed(0)
    data = _loss_batch()
    data["goal"] = torch.randn(*data.shape, 1)
    net = nn.Linear(4, 2)

    class WithGoal(nn.Module):
        def forward(self, observation, goal):
            return net(torch.cat([observation, goal], -1))

    actor = TensorDictModule(WithGoal(), in_keys=["observation", "goal"], out_keys=["action"])
    loss = ResamplingIVLoss(actor, double_sample=True)
    assert "goal" in loss.in_keys and "observation" not in loss.in_keys  # the state comes from resampled_observation
    out = loss(data)
    valid = data["iv_mask"] & data["collector", "mask"]
    rs = data["resampled_observation"][valid]  # [V, S, 3]
    goal = data["goal"][valid].unsqueeze(1).expand(-1, rs.shape[1], -1)
    r = net(torch.cat([rs, goal], -1)) - data["action"][valid].unsqueeze(1)
    torch.testing.assert_close(out["loss_actor"], (r[:, :2].mean(1) * r[:, 2:].mean(1)).mean())
    # an actor whose state input has another name is pointed to with set_keys
    renamed = TensorDictModule(WithGoal(), in_keys=[("agent", "obs"), "goal"], out_keys=["action"])
    with pytest.raises(ValueError, match="set_keys"):
        ResamplingIVLoss(renamed)(data)
    loss = ResamplingIVLoss(renamed, double_sample=True)
    loss.set_keys(observation=("agent", "obs"))
    torch.testing.assert_close(loss(data)["loss_actor"], out["loss_actor"])


def test_probabilistic_actor_is_played_with_its_deterministic_action():
    from tensordict.nn import NormalParamExtractor
    from torchrl.modules import ProbabilisticActor, TanhNormal

    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 4), NormalParamExtractor())
    module = TensorDictModule(net, ["observation"], ["loc", "scale"])
    actor = ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=["action"], distribution_class=TanhNormal)
    data = _loss_batch()
    out = ResamplingIVLoss(actor, double_sample=True)(data)
    valid = data["iv_mask"] & data["collector", "mask"]
    loc = net(data["resampled_observation"][valid])[0]
    r = torch.tanh(loc) - data["action"][valid].unsqueeze(1)  # TanhNormal's deterministic action
    torch.testing.assert_close(out["loss_actor"], (r[:, :2].mean(1) * r[:, 2:].mean(1)).mean(), atol=1e-5, rtol=1e-4)
    out["loss_actor"].backward()
    assert net[0].weight.grad.abs().sum() > 0


def test_sample_mean_value_and_estimator_validation():
    actor = _actor()
    data = _loss_batch()
    valid = data["iv_mask"] & data["collector", "mask"]
    r = actor.module(data["resampled_observation"][valid]) - data["action"][valid].unsqueeze(-2)
    out = ResamplingIVLoss(actor, estimator="sample_mean")(data)
    torch.testing.assert_close(out["loss_actor"], r.mean(1).pow(2).mean())
    assert ResamplingIVLoss(actor, estimator="double_sample").double_sample is True
    with pytest.raises(ValueError, match="estimator must be one of"):
        ResamplingIVLoss(actor, estimator="median")
    with pytest.raises(ValueError, match="contradicts"):
        ResamplingIVLoss(actor, estimator="sample_mean", double_sample=True)


def test_sample_mean_bias_is_the_variance_over_draws_divided_by_s():
    """E|r_bar|^2 = |E r|^2 + tr Var(r) / S for S independent draws (a fixed linear policy)."""
    g = torch.Generator().manual_seed(1)
    steps, s, ds = 20000, 4, 3
    centre = torch.randn(steps, 1, ds, generator=g)
    resampled = centre + 0.5 * torch.randn(steps, s, ds, generator=g)  # draws around each step's centre
    weight = torch.tensor([[1.0, -2.0, 0.5]])
    action = (centre.squeeze(1) @ weight.T) + 0.3  # E[r | step] = -0.3 for every step
    lin = nn.Linear(3, 1, bias=False)
    with torch.no_grad():
        lin.weight.copy_(weight)
    data = TensorDict(action=action, resampled_observation=resampled, iv_mask=torch.ones(steps, dtype=torch.bool),
                      batch_size=[steps])
    value = float(ResamplingIVLoss(lin, estimator="sample_mean")(data)["loss_actor"].detach())
    expected = 0.3**2 + 0.25 * float(weight.pow(2).sum()) / s
    assert value == pytest.approx(expected, rel=0.03)
    unbiased = float(ResamplingIVLoss(lin, estimator="double_sample")(data)["loss_actor"].detach())
    assert unbiased == pytest.approx(0.3**2, abs=0.02)


def test_double_sample_runs_off_on_fixed_draws_and_sample_mean_does_not():
    """A network that can tell a step's two draws apart drives r_1 . r_2 below 0 (its population minimum)."""
    g = torch.Generator().manual_seed(2)
    steps = 256
    data = TensorDict(action=torch.randn(steps, 1, generator=g),
                      resampled_observation=torch.randn(steps, 2, 3, generator=g),
                      iv_mask=torch.ones(steps, dtype=torch.bool), batch_size=[steps])
    finals = {}
    for estimator in ("double_sample", "sample_mean"):
        torch.manual_seed(0)
        net = nn.Sequential(nn.Linear(3, 64), nn.ReLU(), nn.Linear(64, 1))
        loss = ResamplingIVLoss(net, estimator=estimator)
        opt = torch.optim.Adam(net.parameters(), lr=3e-3)
        for _ in range(600):
            opt.zero_grad()
            value = loss(data)["loss_actor"]
            value.backward()
            opt.step()
        finals[estimator] = float(value.detach())
    assert finals["double_sample"] < -1.0  # ran off: far below any achievable (E r)^2 >= 0
    assert 0.0 <= finals["sample_mean"] < 1.0
