"""``benchmarks/bench_linear_systems.py``: its closed-form C2L is the minimiser of C2L's loss, its tables read the rows."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from benchmarks import bench_linear_systems as bench
from c2l_rl import ResamplingIVLoss


def annotated_draws(n=6, t=40, samples=3, ds=3, da=2, seed=0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    centre = torch.randn(n, t, 1, ds, generator=g)  # E[s~ | z]: what the draws share
    draws = centre + 0.3 * torch.randn(n, t, samples, ds, generator=g)
    gain = torch.randn(da, ds, generator=g)
    action = draws.mean(-2) @ gain.T + 0.3 * torch.randn(n, t, da, generator=g)
    mask = torch.ones(n, t, dtype=torch.bool)
    iv_mask = mask.clone()
    iv_mask[:, :2] = False  # the first k steps have no instrument
    return TensorDict({"action": action, "resampled_observation": draws, "iv_mask": iv_mask,
                       "observation": draws[..., 0, :], ("collector", "mask"): mask}, batch_size=[n, t])


def test_double_sample_minimiser_zeroes_the_loss_gradient():
    data = annotated_draws()
    actor = bench.double_sample_minimiser(data)
    loss = ResamplingIVLoss(actor, estimator="double_sample")
    value = loss(data)["loss_actor"]
    grads = torch.autograd.grad(value, list(actor.parameters()))
    assert max(float(g.abs().max()) for g in grads) < 1e-4
    with torch.no_grad():  # the draws share their centre, so the stationary point is a minimum
        actor.module.weight.add_(0.05)
        assert float(loss(data)["loss_actor"]) > float(value)


def test_double_sample_minimiser_needs_two_draws():
    with pytest.raises(ValueError, match="at least 2 draws"):
        bench.double_sample_minimiser(annotated_draws(samples=1))


def rows():
    out = []
    for system in range(4):
        for n in (20, 80):
            for method, error in (("bc", 2.0 + system), ("c2l", 1.0 / n + 0.1 * system)):
                out.append({"system_seed": system, "num_trajectories": n, "method": method,
                            "lag": None if method == "bc" else 2, "gain_error": error})
    return out


def test_tables_pair_the_systems():
    table = bench.comparison_block(rows())
    c2l_line = next(line for line in table.splitlines() if line.startswith("| C2L |") and "4/4" in line)
    assert "| 2 |" in c2l_line  # the lag, then C2L beats BC on every system
    consistency = bench.consistency_block(rows())
    bc_line, c2l_line = (next(line for line in consistency.splitlines() if line.startswith(f"| {m} |"))
                         for m in ("BC", "C2L"))
    assert bc_line.split("|")[-2].strip() == "0/4"  # BC's error does not fall
    assert c2l_line.split("|")[-2].strip() == "4/4"
    assert bench.consistency_block([r for r in rows() if r["num_trajectories"] == 20]) == ""


def test_with_settings_copies_the_config_and_validates():
    cfg = {"resampling": {"num_samples": 2, "batch_size": 32}, "train": {"steps": 10}}
    changed = bench.with_settings(cfg, {"resampling": {"num_samples": 8}})
    assert changed["resampling"] == {"num_samples": 8, "batch_size": 32} and changed["train"] is cfg["train"]
    assert cfg["resampling"]["num_samples"] == 2
    with pytest.raises(ValueError, match="no section 'minimax'"):
        bench.with_settings(cfg, {"minimax": {"lr": 1.0}})
    with pytest.raises(ValueError, match="no setting \\['num_sample'\\]"):
        bench.with_settings(cfg, {"resampling": {"num_sample": 8}})


def test_every_config_variant_changes_real_settings_of_the_main_job():
    cfg = bench.main_job_config()
    for variant, (method, changes) in bench.CONFIG_VARIANTS.items():
        assert method in (*bench.TRAIN_METHODS, *bench.EXACT_METHODS) and variant in bench.LABELS
        assert bench.with_settings(cfg, changes) != cfg


def test_draw_variant_rows_record_their_own_method(tmp_path, monkeypatch):
    out, draws = tmp_path / "rows.jsonl", []
    minimiser = bench.double_sample_minimiser

    def recording(annotated):
        draws.append(annotated["resampled_observation"].shape[-2])
        return minimiser(annotated)

    monkeypatch.setattr(bench, "double_sample_minimiser", recording)
    bench.main(["run", "--systems", "0", "1", "--ns", "3", "--max-steps", "15", "--methods", "c2l_exact_s8",
                "--override", "train.steps=20", "--out", str(out)])
    rows = bench.read_rows(out)
    assert draws == [8, 8]  # the variant's draws per step, not the main job's 2
    assert [(r["system_seed"], r["method"], r["lag"]) for r in rows] == [(0, "c2l_exact_s8", 2), (1, "c2l_exact_s8", 2)]
    assert all(r["gain_error"] >= 0 for r in rows)
    assert "C2L, exact minimiser (S = 8)" in bench.comparison_block(rows)
