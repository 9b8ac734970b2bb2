"""RESULTS.md's generated blocks are what their scripts make of the committed rows.

Each block ``<!-- BEGIN plot_results: profile=... envs=... mse_key=... -->`` ... ``END`` is rebuilt from
``outputs/sweeps`` (rows from uncommitted code left out), each ``<!-- BEGIN bench_stage1: ... -->`` block
from ``benchmarks/results/stage1_gym.jsonl``, each ``bench_linear_systems`` block from
``benchmarks/results/linear_systems.jsonl``, each ``bench_instrument_strength`` block from
``benchmarks/results/instrument_strength.jsonl``, each ``bench_resampling_spread`` block from
``benchmarks/results/resampling_spread.jsonl`` and each ``bench_stage2_regime`` block from
``benchmarks/results/stage2_regime.jsonl``; each is compared character for character, so a number in a
generated table cannot drift from the rows it came from.
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from benchmarks import (bench_instrument_strength, bench_linear_systems, bench_resampling_spread, bench_stage1,
                        bench_stage2_regime)
from c2l_rl._markdown import read_block
from recipes import plot_results

ROOT = Path(__file__).resolve().parents[1]
RESULTS_MD = ROOT / "RESULTS.md"
BLOCKS = re.findall(r"<!-- BEGIN plot_results: (.+?) -->", RESULTS_MD.read_text())
#: The benchmarks whose blocks RESULTS.md holds: ``{source: (its blocks, a function giving its committed rows)}``.
BENCHMARKS = {
    bench_stage1.BLOCK_SOURCE: (bench_stage1.RESULTS_MD_BLOCKS,
                                lambda: bench_stage1._rows(bench_stage1.RESULTS / "stage1_gym.jsonl")),
    bench_linear_systems.BLOCK_SOURCE: (bench_linear_systems.RESULTS_MD_BLOCKS, bench_linear_systems.read_rows),
    bench_instrument_strength.BLOCK_SOURCE: (bench_instrument_strength.RESULTS_MD_BLOCKS,
                                             bench_instrument_strength.read_rows),
    bench_resampling_spread.BLOCK_SOURCE: (bench_resampling_spread.RESULTS_MD_BLOCKS,
                                           bench_resampling_spread.read_rows),
    bench_stage2_regime.BLOCK_SOURCE: (bench_stage2_regime.RESULTS_MD_BLOCKS, bench_stage2_regime.read_rows),
}
BENCH_BLOCKS = [(source, name) for source in BENCHMARKS
                for name in re.findall(rf"<!-- BEGIN {source}: (.+?) -->", RESULTS_MD.read_text())]


def test_results_md_has_generated_blocks():
    assert BLOCKS, "RESULTS.md holds no plot_results block"


@pytest.mark.parametrize("name", BLOCKS)
def test_generated_block_matches_the_committed_rows(name):
    options = plot_results.block_options(name)
    expected = plot_results.block_markdown(ROOT / "outputs" / "sweeps", options)
    assert expected.strip(), f"no committed rows for {name}"
    assert plot_results.read_block(RESULTS_MD, name) == expected.strip("\n") + "\n", (
        f"RESULTS.md block {name!r} is stale: run python recipes/plot_results.py profile={options['profile']} "
        f"results_md=RESULTS.md" + (f" envs=[{','.join(options['envs'])}]" if options["envs"] else "")
        + (f" compare={options['compare']}" if options["compare"] else ""))


@pytest.mark.parametrize(("source", "name"), BENCH_BLOCKS)
def test_benchmark_block_matches_the_committed_rows(source, name):
    blocks, rows = BENCHMARKS[source]
    assert read_block(RESULTS_MD, name, source=source) == blocks[name](rows()), (
        f"RESULTS.md block {name!r} is stale: run python benchmarks/{source}.py report --results-md RESULTS.md")


def test_splice_block_replaces_only_the_block(tmp_path):
    name = plot_results.block_name(profile="quick", envs=["A"])
    begin, end = plot_results.block_markers(name)
    path = tmp_path / "R.md"
    path.write_text(f"intro\n{begin}\nold\n{end}\noutro\n")
    plot_results.splice_block(path, name, "new 1\nnew 2\n")
    assert path.read_text() == f"intro\n{begin}\nnew 1\nnew 2\n{end}\noutro\n"
    assert plot_results.read_block(path, name) == "new 1\nnew 2\n"
    path.write_text("no markers\n")
    with pytest.raises(ValueError, match="exactly one"):
        plot_results.splice_block(path, name, "x")


def test_stage2_diagnosis_block_matches_its_rows():
    source = bench_stage2_regime.BLOCK_SOURCE
    for name, build in bench_stage2_regime.RESULTS_MD_BLOCKS.items():
        path = ROOT / "benchmarks" / "results" / "stage2_diagnosis.md"
        assert read_block(path, name, source=source) == build(bench_stage2_regime.read_rows()), (
            f"{path.name} block {name!r} is stale: run python benchmarks/bench_stage2_regime.py report "
            "--results-md RESULTS.md benchmarks/results/stage2_diagnosis.md")
