"""The regime curves train each candidate exactly as torch's Adam(weight_decay=w) would, and pair them."""
import pytest
import torch
from tensordict import TensorDict

from c2l_rl import collect_demonstrations, load_expert, make_env
from c2l_rl.training.convergence import split_trajectories
from c2l_rl.training.loop import valid_steps
from c2l_rl.training.regime import RegimeCurves, choose_weight_decay, imitation_regime_curves


@pytest.fixture(scope="module")
def linear_data():
    env = make_env("Linear", batch_size=[10], max_steps=60)
    return collect_demonstrations(env, load_expert("Linear"), 10, max_steps=60, seed=3,
                                  confounding={"duration": 3, "scale": 0.3})


def _reference_curve(data, weight_decay, *, lr, steps, batch_size, seed, eval_every):
    """The held-out curve of a plain nn.Linear policy trained by torch.optim.Adam(weight_decay=...), with the
    random draws made in the order imitation_regime_curves makes them."""
    kept, held = split_trajectories(data, 0.2, seed=seed)
    train, heldout = valid_steps(kept, ("collector", "mask")), valid_steps(held, ("collector", "mask"))
    x, y = train["observation"].float(), train["action"].float()
    generator = torch.Generator().manual_seed(seed)
    torch.randperm(x.shape[0], generator=generator)  # the train-loss probe
    bound = 1.0 / x.shape[-1] ** 0.5
    weight = (torch.rand(1, x.shape[-1], y.shape[-1], generator=generator) * 2 - 1) * bound
    bias = (torch.rand(1, 1, y.shape[-1], generator=generator) * 2 - 1) * bound
    policy = torch.nn.Linear(x.shape[-1], y.shape[-1])
    with torch.no_grad():
        policy.weight.copy_(weight[0].T)
        policy.bias.copy_(bias[0, 0])
    optimizer = torch.optim.Adam(policy.parameters(), lr=lr, weight_decay=weight_decay)
    curve = []
    for step in range(1, steps + 1):
        idx = torch.randint(x.shape[0], (batch_size,), generator=generator)
        loss = ((policy(x[idx]) - y[idx]) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % eval_every == 0:
            with torch.no_grad():
                curve.append(float(((policy(heldout["observation"]) - heldout["action"]) ** 2).mean()))
    return curve


def test_each_candidate_trains_as_torch_adam_with_that_weight_decay(linear_data):
    options = dict(lr=1e-2, steps=200, batch_size=64, seed=5, eval_every=50)
    curves = imitation_regime_curves(linear_data, [0.0, 0.3], hidden_sizes=[], **options)
    for i, wd in enumerate([0.0, 0.3]):
        reference = _reference_curve(linear_data, wd, **options)
        torch.testing.assert_close(torch.tensor(curves.heldout_loss[i]), torch.tensor(reference), rtol=1e-4,
                                   atol=1e-6)


def test_candidates_are_independent_and_paired(linear_data):
    options = dict(hidden_sizes=[16], lr=3e-3, steps=150, batch_size=32, eval_every=50, seed=1)
    together = imitation_regime_curves(linear_data, [0.0, 0.1, 0.0], **options)
    alone = imitation_regime_curves(linear_data, [0.1], **options)
    # the same weight decay twice: the same initial weights and batches give the same curve
    assert together.heldout_loss[0] == pytest.approx(together.heldout_loss[2], rel=1e-5)
    # training beside other candidates changes nothing
    assert together.heldout_loss[1] == pytest.approx(alone.heldout_loss[0], rel=1e-4)
    assert together.steps == [50, 100, 150]
    assert together.num_train_trajectories + together.num_heldout_trajectories == linear_data.shape[0]


def test_a_strong_regulariser_loses_on_held_out_loss(linear_data):
    curves = imitation_regime_curves(linear_data, [0.0, 10.0], hidden_sizes=[], lr=1e-2, steps=400, eval_every=100,
                                     batch_size=128, seed=0)
    assert curves.final()[1] > 1.3 * curves.final()[0]
    assert choose_weight_decay([curves]) == 0.0


def test_diagnostics_see_the_held_out_states(linear_data):
    seen = {}

    def record(actions, observations):
        seen["shape"] = (tuple(actions.shape), tuple(observations.shape))
        return actions.abs().mean(dim=(1, 2))

    curves = imitation_regime_curves(linear_data, [0.0, 1e-3], hidden_sizes=[], steps=20, eval_every=10,
                                     seed=0, diagnostics={"size": record})
    k, m, da = seen["shape"][0]
    assert (k, da) == (2, linear_data["action"].shape[-1]) and seen["shape"][1][0] == m
    assert len(curves.diagnostics["size"][0]) == 2 and len(curves.final("size")) == 2


def test_choose_weight_decay_rule_and_errors():
    def curves(final):
        return RegimeCurves([0.0, 1e-3, 1e-2], [1], [[v] for v in final], [[v] for v in final])

    # wd 1e-3 is near-best in both cells; 0 is best in one and far off in the other
    assert choose_weight_decay([curves([1.0, 1.05, 2.0]), curves([3.0, 1.0, 1.1])]) == 1e-3
    assert choose_weight_decay([curves([1.0, 1.0, 1.0])]) == 0.0  # ties go to the smaller weight decay
    with pytest.raises(ValueError, match="at least one"):
        choose_weight_decay([])
    other = RegimeCurves([0.0], [1], [[1.0]], [[1.0]])
    with pytest.raises(ValueError, match="same weight_decays"):
        choose_weight_decay([curves([1.0, 1.0, 1.0]), other])


@pytest.mark.parametrize("kwargs, message", [
    ({"weight_decays": []}, "weight_decays"),
    ({"weight_decays": [-1.0]}, "weight_decays"),
    ({"steps": 0}, "steps"),
    ({"holdout_fraction": 1.5}, "holdout_fraction"),
])
def test_bad_arguments(linear_data, kwargs, message):
    options = {"weight_decays": [0.0], "steps": 5, **kwargs}
    with pytest.raises(ValueError, match=message):
        imitation_regime_curves(linear_data, **options)


def test_flat_data_is_refused():
    with pytest.raises(ValueError, match=r"\[N, T\]"):
        imitation_regime_curves(TensorDict(observation=torch.zeros(5, 2), batch_size=[5]), [0.0])
