"""OptimisticAdam: convergence on the bilinear game, exact update rule, options, state dict."""
from __future__ import annotations

import io
import math

import pytest
import torch

from c2l_rl import OptimisticAdam


def _bilinear_distances(make_optimizer, steps: int) -> list[float]:
    """Plays ``min_x max_y x * y`` from (1, 1); returns the distance to (0, 0) after every step."""
    x = torch.nn.Parameter(torch.tensor(1.0))
    y = torch.nn.Parameter(torch.tensor(1.0))
    opt = make_optimizer([{"params": [x]}, {"params": [y], "maximize": True}])
    distances = []
    for _ in range(steps):
        opt.zero_grad()
        (x * y).backward()
        opt.step()
        distances.append(math.hypot(x.item(), y.item()))
    return distances


START = math.sqrt(2.0)


def test_bilinear_game_optimistic_converges_where_simultaneous_methods_spiral_out():
    lr, steps = 0.1, 1000
    gda = _bilinear_distances(lambda g: torch.optim.SGD(g, lr=lr), steps)
    adam = _bilinear_distances(lambda g: torch.optim.Adam(g, lr=lr, betas=(0.0, 0.999)), steps)
    oadam = _bilinear_distances(lambda g: OptimisticAdam(g, lr=lr, betas=(0.0, 0.999)), steps)
    # simultaneous gradient descent-ascent: |z| grows by sqrt(1 + lr^2) per step
    assert gda[-1] > 10 * START
    # simultaneous Adam spirals out as well (measured ~4.7)
    assert min(adam[-100:]) > 2 * START
    # optimistic Adam contracts to the equilibrium (measured ~1e-28)
    assert max(oadam[-100:]) < 1e-6


def test_bilinear_game_with_swamy_betas_stays_within_order_lr():
    """betas=(0, 0.01) normalise every step to ~lr: an O(lr) orbit around the equilibrium, not divergence."""
    lr, steps = 0.1, 1000
    adam = _bilinear_distances(lambda g: torch.optim.Adam(g, lr=lr, betas=(0.0, 0.01)), steps)
    oadam = _bilinear_distances(lambda g: OptimisticAdam(g, lr=lr, betas=(0.0, 0.01)), steps)
    assert min(adam[-100:]) > 1.5 * START  # measured ~3.0
    assert max(oadam[-100:]) < 3 * lr  # measured ~0.25


def test_update_rule_is_two_u_t_minus_u_previous():
    lr, (b1, b2), eps = 0.1, (0.5, 0.9), 1e-8
    p = torch.nn.Parameter(torch.tensor([1.0, -2.0]))
    opt = OptimisticAdam([p], lr=lr, betas=(b1, b2), eps=eps)
    grads = [torch.tensor([0.5, -1.0]), torch.tensor([2.0, 0.25]), torch.tensor([-1.0, 1.0])]
    expected = p.detach().clone()
    m = torch.zeros(2)
    v = torch.zeros(2)
    prev = torch.zeros(2)
    for t, g in enumerate(grads, start=1):
        p.grad = g.clone()
        opt.step()
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        u = (m / (1 - b1**t)) / ((v / (1 - b2**t)).sqrt() + eps)
        expected = expected - lr * (2 * u - prev)
        prev = u
        torch.testing.assert_close(p.detach(), expected, rtol=1e-6, atol=1e-6)


def test_maximize_equals_minimizing_the_negated_loss():
    torch.manual_seed(0)
    target = torch.randn(5)
    a = torch.nn.Parameter(torch.zeros(5))
    b = torch.nn.Parameter(torch.zeros(5))
    opt_a = OptimisticAdam([a], lr=0.05, maximize=True)
    opt_b = OptimisticAdam([b], lr=0.05)
    for _ in range(300):
        for p, opt, sign in ((a, opt_a, -1.0), (b, opt_b, 1.0)):
            opt.zero_grad()
            (sign * (p - target).pow(2).sum()).backward()
            opt.step()
    torch.testing.assert_close(a.detach(), b.detach(), rtol=0, atol=0)
    assert (a - target).abs().max() < 0.05


def test_l2_weight_decay_is_a_quadratic_penalty_in_the_loss():
    torch.manual_seed(0)
    x = torch.randn(20, 3)
    y = torch.randn(20)
    wd = 0.3
    p1 = torch.nn.Parameter(torch.ones(3))
    p2 = torch.nn.Parameter(torch.ones(3))
    opt1 = OptimisticAdam([p1], lr=0.01, weight_decay=wd)
    opt2 = OptimisticAdam([p2], lr=0.01)
    for _ in range(30):
        opt1.zero_grad()
        ((x @ p1 - y).pow(2).mean()).backward()
        opt1.step()
        opt2.zero_grad()
        ((x @ p2 - y).pow(2).mean() + 0.5 * wd * p2.pow(2).sum()).backward()
        opt2.step()
    torch.testing.assert_close(p1.detach(), p2.detach(), rtol=1e-5, atol=1e-6)


def test_decoupled_weight_decay_shrinks_the_weights_directly():
    p = torch.nn.Parameter(torch.tensor([2.0, -4.0]))
    lr, wd, steps = 0.1, 0.5, 7
    opt = OptimisticAdam([p], lr=lr, weight_decay=wd, decoupled_weight_decay=True)
    for _ in range(steps):
        p.grad = torch.zeros(2)  # no loss gradient: only the decay acts
        opt.step()
    torch.testing.assert_close(p.detach(), torch.tensor([2.0, -4.0]) * (1 - lr * wd) ** steps)
    # the L2 form instead feeds the decay through Adam's normalisation (steps of ~lr)
    q = torch.nn.Parameter(torch.tensor([2.0, -4.0]))
    opt = OptimisticAdam([q], lr=lr, weight_decay=wd)
    q.grad = torch.zeros(2)
    opt.step()
    torch.testing.assert_close(q.detach(), torch.tensor([2.0 - 2 * lr, -4.0 + 2 * lr]), rtol=1e-5, atol=1e-6)


def test_state_dict_round_trip_continues_identically():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 1))
    x, y = torch.randn(32, 4), torch.randn(32, 1)

    def train(model, opt, steps):
        for _ in range(steps):
            opt.zero_grad()
            torch.nn.functional.mse_loss(model(x), y).backward()
            opt.step()

    opt = OptimisticAdam(net.parameters(), lr=1e-2, betas=(0.0, 0.01), weight_decay=1e-3)
    train(net, opt, 5)
    buffer = io.BytesIO()
    torch.save({"model": net.state_dict(), "opt": opt.state_dict()}, buffer)
    buffer.seek(0)
    saved = torch.load(buffer, weights_only=True)
    clone = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 1))
    clone.load_state_dict(saved["model"])
    opt_clone = OptimisticAdam(clone.parameters(), lr=1.0)  # hyperparameters come from the state dict
    opt_clone.load_state_dict(saved["opt"])
    assert opt_clone.param_groups[0]["lr"] == 1e-2 and opt_clone.param_groups[0]["betas"] == (0.0, 0.01)
    train(net, opt, 5)
    train(clone, opt_clone, 5)
    for a, b in zip(net.parameters(), clone.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    state = opt.state_dict()["state"][0]
    assert set(state) == {"step", "exp_avg", "exp_avg_sq", "prev_update"} and float(state["step"]) == 10


def test_parameters_without_gradient_are_left_alone():
    a = torch.nn.Parameter(torch.ones(2))
    b = torch.nn.Parameter(torch.ones(2))
    opt = OptimisticAdam([a, b], lr=0.1)
    a.sum().backward()
    opt.step()
    assert torch.equal(b.detach(), torch.ones(2)) and b not in opt.state
    assert not torch.equal(a.detach(), torch.ones(2))


def test_closure_is_evaluated_and_returned():
    p = torch.nn.Parameter(torch.tensor(3.0))
    opt = OptimisticAdam([p], lr=0.1)

    def closure():
        opt.zero_grad()
        loss = p**2
        loss.backward()
        return loss

    assert opt.step(closure).item() == 9.0
    assert p.item() < 3.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(lr=-1.0), "lr"),
        (dict(lr=float("nan")), "lr"),
        (dict(betas=(1.0, 0.9)), "betas"),
        (dict(betas=(0.0,)), "betas"),
        (dict(eps=0.0), "eps"),
        (dict(weight_decay=-0.1), "weight_decay"),
    ],
)
def test_invalid_options_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        OptimisticAdam([torch.nn.Parameter(torch.ones(1))], **kwargs)


def test_invalid_group_option_raises():
    with pytest.raises(ValueError, match="lr"):
        OptimisticAdam([{"params": [torch.nn.Parameter(torch.ones(1))], "lr": -0.5}])
