"""``benchmarks/bench_instrument_strength.py``: one row per (lag, instrument) of the usable steps, and its table."""
from __future__ import annotations

import torch
from tensordict import TensorDict

from benchmarks import bench_instrument_strength as bench


def ar_demonstrations(n=8, t=300, rho=0.9, seed=0) -> TensorDict:
    """A scalar AR(1) state ``s_t = rho s_{t-1} + a_{t-1}`` with i.i.d. actions: ``corr(s_t, s_{t-k}) = rho^k``."""
    g = torch.Generator().manual_seed(seed)
    actions = torch.randn(n, t, 1, generator=g)
    states = torch.zeros(n, t, 1)
    for step in range(1, t):
        states[:, step] = rho * states[:, step - 1] + actions[:, step - 1]
    mask = torch.ones(n, t, dtype=torch.bool)
    mask[-1, t // 2:] = False  # a shorter last episode: its padding is not a usable step
    return TensorDict({"observation": states, "action": actions, ("collector", "mask"): mask}, batch_size=[n, t])


def test_lag_rows_measure_the_usable_steps_of_each_lag():
    data = ar_demonstrations()
    rows = bench.lag_rows(data, [1, 3], duration=3)
    assert [(r["lag"], r["instrument"], r["valid"]) for r in rows] == [
        (1, "state", False), (1, "state_action", False), (3, "state", True), (3, "state_action", True)]
    by_key = {(r["lag"], r["instrument"]): r for r in rows}
    assert abs(by_key[1, "state"]["weakest"] - 0.9) < 0.03 and abs(by_key[3, "state"]["weakest"] - 0.9**3) < 0.05
    # a_{t-k-1} adds the part of s_{t-k} that s_{t-k-1} left out: the state-action instrument is no weaker
    assert by_key[3, "state_action"]["weakest"] >= by_key[3, "state"]["weakest"] - 1e-9
    assert by_key[1, "state"]["num_rows"] == 7 * 299 + 149 and by_key[1, "state_action"]["num_rows"] == 7 * 298 + 148


def test_strength_block_averages_over_the_seeds():
    rows = []
    for seed in range(3):
        for row in bench.lag_rows(ar_demonstrations(seed=seed), [1, 3], duration=3):
            rows.append({"env": "AR", "seed": seed, "num_trajectories": 8, "duration": 3, **row})
    table = bench.strength_block(rows)
    state_lag_3 = next(line for line in table.splitlines() if line.startswith("| state | 3 |"))
    assert "| yes | 3 |" in state_lag_3
    assert bench.strength_block([]) == ""


def test_linear_systems_block_ranks_the_systems_by_strength():
    strength, gains = [], []
    for system, weakest in enumerate([0.6, 0.4, 0.2, 0.1]):
        for n in (20, 80):
            for lag in (1, 2):
                strength.append({"kind": "linear_systems", "system_seed": system, "num_trajectories": n, "lag": lag,
                                 "duration": 3, "weakest": weakest, "cragg_donald": 100 * weakest,
                                 "settings_hash": "h"})
            gains += [{"system_seed": system, "num_trajectories": n, "method": "c2l", "gain_error": 1 - weakest,
                       "settings_hash": "h"},
                      {"system_seed": system, "num_trajectories": n, "method": "bc", "gain_error": 2.0 + system % 2,
                       "settings_hash": "h"},
                      {"system_seed": system, "num_trajectories": n, "method": "c2l_star", "gain_error": 0.5,
                       "settings_hash": "another dataset"}]
    table = bench.linear_systems_block(strength, gains)
    c2l = next(line for line in table.splitlines() if line.startswith("| C2L |"))
    assert c2l.count("-1.00") == 2  # the weaker the instrument, the larger C2L's error, at both N
    assert "C2L*" not in table  # rows of other datasets are not joined
    assert "| 3 | 0.100 | 0.100 | 10.0 | 3.000 | 0.900 |" in table
    assert bench.linear_systems_block([r for r in strength if r["kind"] == "t2"], gains) == ""
