"""bench_stage2_resampler: the oracle resampler's run on a small Linear cell, and its paired table."""
from __future__ import annotations

import json

from benchmarks import bench_stage2_resampler as bench


def test_run_pairs_the_library_and_the_oracle_resampler_per_seed(tmp_path):
    """One tiny Linear cell: both resamplers train C2L and are evaluated on the same episodes; the table pairs them
    by seed and counts where the oracle is better; a rerun at the same commit skips the rows it has."""
    out = tmp_path / "rows.jsonl"
    args = ["run", "--envs", "Linear", "--ns", "10", "--seeds", "0", "1", "--threads", "1", "--out", str(out),
            "--override", f"data_root={tmp_path / 'data'}", "train.steps=100", "eval_episodes=2", "max_steps_cap=30"]
    bench.main(args)
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert sorted((r["seed"], r["resampler"]) for r in rows) == [(0, "library"), (0, "oracle"), (1, "library"),
                                                                 (1, "oracle")]
    assert all(r["status"] == "ok" and r["lag"] == 2 for r in rows)
    assert len({r["eval_seed"] for r in rows if r["seed"] == 0}) == 1  # the same evaluation episodes per seed
    assert rows[0]["mse_clean"] != rows[1]["mse_clean"]  # the resamplers' draws differ
    table = bench.resampler_table(rows)
    assert "| Linear | c2l (2) | 10 | `mse_clean` |" in table and "/2 |" in table
    bench.main(args)
    assert len(out.read_text().splitlines()) == 4
