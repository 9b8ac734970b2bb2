"""The T1 / T2 sweep recipes: Hydra multirun cells write rows, re-runs skip them, plots are drawn.

The sweeps run as real ``python recipes/sweep_*.py -m ...`` subprocesses on the Linear env with
tiny cells (short episodes, a few training steps): the first T1 run through the joblib launcher
(two jobs at once sharing one dataset), the others through Hydra's basic launcher (in-process,
cheaper to start).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
RECIPES = ROOT / "recipes"
sys.path.insert(0, str(RECIPES))

import sweep_utils  # noqa: E402


def run_sweep(script: str, tmp: Path, *overrides: str) -> str:
    """Runs a sweep recipe as a Hydra multirun in ``tmp``; returns its combined output."""
    cmd = [sys.executable, str(RECIPES / script), "-m",
           f"results_root={tmp / 'results'}", f"data_root={tmp / 'data'}",
           f"hydra.sweep.dir={tmp / 'multirun'}", *overrides]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True, timeout=300)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    return out


def rows_in(folder: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))}


IV_CELLS = ("env=Linear", "study=trajectories", "num_trajectories=10,20", "hydra.sweeper.params.rep=0",
            "max_trajectories=20", "max_steps_cap=120", "max_lag=4")


@pytest.fixture(scope="module")
def iv_sweep(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("iv")
    first = run_sweep("sweep_iv.py", tmp, *IV_CELLS)
    second = run_sweep("sweep_iv.py", tmp, *IV_CELLS, "hydra/launcher=basic")  # in-process: cheaper
    return tmp, first, second


def test_iv_sweep_writes_one_row_per_cell_from_one_cached_dataset(iv_sweep):
    tmp, first, _ = iv_sweep
    rows = rows_in(tmp / "results" / "iv" / "quick" / "Linear")
    assert sorted(rows) == ["d3_normal_N10_rep0", "d3_normal_N20_rep0"]
    for name, row in rows.items():
        assert row["num_trajectories"] == int(name.split("_N")[1].split("_")[0])
        assert row["true_lag"] == 2 and len(row["p_values"]) == 4
        assert row["exact"] == (row["lag"] == 2)
        assert row["valid"] == (row["lag"] is not None and row["lag"] >= 2)
        assert row["num_steps"] == row["num_trajectories"] * 120  # Linear episodes run to the cap
    # Both N share the dataset of rep 0, collected once at max_trajectories = 20.
    datasets = [p for p in (tmp / "data" / "Linear").iterdir() if p.is_dir() and not p.name.endswith(".derived")]
    assert len(datasets) == 1 and {r["dataset"] for r in rows.values()} == {datasets[0].name}
    assert first.count("collecting dataset") == 1


def test_iv_rerun_skips_finished_cells(iv_sweep):
    tmp, _, second = iv_sweep
    assert second.count("[skip]") == 2 and "collecting dataset" not in second
    rows = rows_in(tmp / "results" / "iv" / "quick" / "Linear")
    assert all(r["wall_s"] < 60 for r in rows.values())


def test_policy_sweep_and_plots(tmp_path):
    out = run_sweep("sweep_policy.py", tmp_path, "env=Linear", "setting=confounded", "method=bc,c2l",
                    "num_trajectories=10", "hydra.sweeper.params.seed=0", "max_trajectories=10",
                    "max_steps_cap=60", "train.steps=60", "eval_episodes=1", "max_lag=3",
                    "hydra/launcher=basic")  # sequential in-process; the T1 test covers joblib
    rows = rows_in(tmp_path / "results" / "policy" / "quick" / "Linear")
    assert sorted(rows) == ["confounded_bc_N10_seed0", "confounded_c2l_N10_seed0"]
    bc, c2l = rows["confounded_bc_N10_seed0"], rows["confounded_c2l_N10_seed0"]
    assert bc["status"] == "ok" and bc["lag"] is None
    for row in (bc, c2l):
        assert row["dataset"] == bc["dataset"] and row["num_steps"] == 600
        if row["status"] == "ok":
            assert row["mse_clean"] >= 0 and row["gain_error"] >= 0 and row["J"] < 0
    assert c2l["status"] in ("ok", "no_instrument")
    if c2l["status"] == "ok":
        assert c2l["lag"] == c2l["stage1_lag"] >= 1
    # C2L reused the BC policy that the BC cell cached (same dataset, N, seed, settings).
    derived = [p for p in (tmp_path / "data" / "Linear").iterdir() if p.name.endswith(".derived")]
    assert len(derived) == 1 and len(list(derived[0].glob("bc_N10_seed0_*.pt"))) == 1
    assert out.count("[done]") == 2

    import plot_results

    # Put T1 rows next to the T2 rows so that every figure kind is drawn.
    for d, dist, lag in ((3, "normal", 2), (4, "normal", 4), (3, "laplace", None)):
        iv_row = {"sweep": "iv", "env": "Linear", "duration": d, "distribution": dist, "num_trajectories": 50,
                  "rep": 0, "lag": lag, "exact": lag == d - 1, "valid": lag is not None and lag >= d - 1,
                  "settings_hash": "x", "wall_s": 1.0}
        sweep_utils.write_json_atomic(tmp_path / "results" / "iv" / "quick" / "Linear" / f"{d}{dist}.json", iv_row)
    written = plot_results.main(["--results", str(tmp_path / "results"), "--profile", "quick",
                                 "--out", str(tmp_path / "figures"), "--tables", str(tmp_path / "tables.md")])
    pngs = sorted(p.name for p in written if p.suffix == ".png")
    assert pngs == ["iv_distributions_quick.png", "iv_durations_quick.png", "iv_trajectories_quick.png",
                    "policy_confounded_quick.png"]
    for name in pngs:
        assert (tmp_path / "figures" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    tables = (tmp_path / "tables.md").read_text()
    assert "| 3 | normal | 50 | 100% (1) | 100% (1) |" in tables
    assert "| 4 | normal | 50 | 0% (1) | 100% (1) |" in tables and "| 3 | laplace | 50 | 0% (1) | 0% (1) |" in tables
    assert f"| BC | {bc['mse_confounded']:.3g} ± 0 |" in tables


# ----------------------------------------------------------------------------- helpers, in-process
def test_dataset_cache_reuses_prefix_and_is_reproducible(tmp_path):
    spec = sweep_utils.DatasetSpec(env="Linear", duration=3, distribution="laplace", scale=0.5, max_steps=30,
                                   num_trajectories=6, seed=3, num_envs=6, expert="lqr")
    data, path, seconds = sweep_utils.get_demonstrations(spec, tmp_path)
    again, path2, seconds2 = sweep_utils.get_demonstrations(spec, tmp_path)
    assert path == path2 and seconds > 0 and seconds2 == 0
    fresh = sweep_utils._collect(spec, progress=False)
    assert torch.equal(fresh["action"], data["action"].clone())
    subset = sweep_utils.first_trajectories(data, 4)
    assert subset.shape == torch.Size([4, 30]) and torch.equal(subset["observation"], fresh["observation"][:4])
    with pytest.raises(ValueError, match="raise max_trajectories"):
        sweep_utils.first_trajectories(data, 7)
    other = sweep_utils.DatasetSpec(**{**spec.__dict__, "seed": 4})
    assert other.key != spec.key and not list(tmp_path.glob("Linear/.*tmp"))


def test_run_cell_skips_finished_and_recomputes_stale_cells(tmp_path):
    calls = []

    def compute(cfg):
        calls.append(cfg["alpha"])
        return {"lag": 2, "p": float("nan")}

    cfg = {"env": "Linear", "rep": 0, "alpha": 0.01, "profile_name": "quick", "results_root": str(tmp_path),
           "threads": 1, "max_steps": 200, "max_steps_cap": 100}
    kwargs = dict(sweep="iv", cell={"env": "Linear", "rep": 0}, cell_keys=("env", "rep"), name="c", compute=compute)
    row = sweep_utils.run_cell(cfg, **kwargs)
    assert row["lag"] == 2 and row["p"] is None and row["settings"]["max_steps"] == 100  # capped, NaN -> null
    assert sweep_utils.run_cell(cfg, **kwargs)["created"] == row["created"] and calls == [0.01]
    changed = sweep_utils.run_cell({**cfg, "alpha": 0.05}, **kwargs)
    assert calls == [0.01, 0.05] and changed["settings_hash"] != row["settings_hash"]
    assert sweep_utils.run_cell({**cfg, "alpha": 0.05, "threads": 1, "tag": ""}, **kwargs) == changed
    assert json.loads((tmp_path / "iv" / "quick" / "Linear" / "c.json").read_text()) == changed


def test_cached_computes_once_and_finished_row_detects_stale(tmp_path):
    calls = []

    def compute():
        calls.append(1)
        return {"lag": 2}

    save = lambda v, p: p.write_text(json.dumps(v))  # noqa: E731
    load = lambda p: json.loads(p.read_text())  # noqa: E731
    assert sweep_utils.cached(tmp_path / "a.json", compute, save=save, load=load) == {"lag": 2}
    assert sweep_utils.cached(tmp_path / "a.json", compute, save=save, load=load) == {"lag": 2}
    assert len(calls) == 1
    row_path = sweep_utils.write_json_atomic(tmp_path / "row.json", {"settings_hash": "abc", "x": 1.5})
    assert sweep_utils.finished_row(row_path, "abc") == {"settings_hash": "abc", "x": 1.5}
    assert sweep_utils.finished_row(row_path, "def") is None
    assert sweep_utils.finished_row(tmp_path / "missing.json", "abc") is None
    assert sweep_utils.stable_hash({"a": 1, "b": [1, 2]}) == sweep_utils.stable_hash({"b": [1, 2], "a": 1})
    assert sweep_utils.stable_hash({"a": 1}) != sweep_utils.stable_hash({"a": 2})
