"""RESULTS.md's generated blocks are what their scripts make of the committed rows.

Each block ``<!-- BEGIN plot_results: profile=... envs=... mse_key=... -->`` ... ``END`` is rebuilt from
``outputs/sweeps`` (rows from uncommitted code left out), each ``<!-- BEGIN bench_stage1: ... -->`` block
from ``benchmarks/results/stage1_gym.jsonl``, each ``bench_linear_systems`` block from
``benchmarks/results/linear_systems.jsonl``, each ``bench_instrument_strength`` block from
``benchmarks/results/instrument_strength.jsonl``, each ``bench_resampling_spread`` block from
``benchmarks/results/resampling_spread.jsonl`` and each ``bench_stage2_regime`` block from
``benchmarks/results/stage2_regime.jsonl`` (those of ``bench_stage2_game`` in ``stage2_diagnosis.md``, from
``benchmarks/results/stage2_game.jsonl``) and each ``bench_training`` block from
``benchmarks/results/training.jsonl``; each is compared character for character, so a number in a generated
table cannot drift from the rows it came from.

The prose around the blocks quotes no measured number (:func:`prose_numbers`): a decimal, a percentage, a
ratio or a fraction outside a generated block fails the test, so a sentence cannot drift from the rows either.
Integers (N, seeds, lags, counts of settings), commands in backticks or code fences and the papers' claims
(a quote that opens with ``> **Claim``) are allowed.
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from benchmarks import (bench_instrument_strength, bench_linear_systems, bench_resampling_spread, bench_stage1,
                        bench_stage2_game, bench_stage2_regime, bench_training)
from c2l_rl._markdown import read_block
from c2l_rl.experiments.results import blocks

ROOT = Path(__file__).resolve().parents[1]
RESULTS_MD = ROOT / "RESULTS.md"
BLOCKS = re.findall(r"<!-- BEGIN plot_results: (.+?) -->", RESULTS_MD.read_text())
#: The benchmarks whose blocks RESULTS.md holds: ``{source: (its blocks, a function giving its committed rows)}``.
BENCHMARKS = {
    bench_stage1.BLOCK_SOURCE: (bench_stage1.RESULTS_MD_BLOCKS, bench_stage1.gym_rows),
    bench_linear_systems.BLOCK_SOURCE: (bench_linear_systems.RESULTS_MD_BLOCKS, bench_linear_systems.read_rows),
    bench_instrument_strength.BLOCK_SOURCE: (bench_instrument_strength.RESULTS_MD_BLOCKS,
                                             bench_instrument_strength.read_rows),
    bench_resampling_spread.BLOCK_SOURCE: (bench_resampling_spread.RESULTS_MD_BLOCKS,
                                           bench_resampling_spread.read_rows),
    bench_stage2_regime.BLOCK_SOURCE: (bench_stage2_regime.RESULTS_MD_BLOCKS, bench_stage2_regime.read_rows),
    bench_training.BLOCK_SOURCE: (bench_training.RESULTS_MD_BLOCKS, bench_training.read_rows),
}
BENCH_BLOCKS = [(source, name) for source in BENCHMARKS
                for name in re.findall(rf"<!-- BEGIN {source}: (.+?) -->", RESULTS_MD.read_text())]


def test_results_md_has_generated_blocks():
    assert BLOCKS, "RESULTS.md holds no plot_results block"


@pytest.mark.parametrize("name", BLOCKS)
def test_generated_block_matches_the_committed_rows(name):
    options = blocks.block_options(name)
    expected = blocks.block_markdown(ROOT / "outputs" / "sweeps", options)
    assert expected.strip(), f"no committed rows for {name}"
    assert blocks.read_block(RESULTS_MD, name) == expected.strip("\n") + "\n", (
        f"RESULTS.md block {name!r} is stale: run python recipes/plot_results.py profile={options['profile']} "
        f"mse_key={options['mse_key']} results_md=RESULTS.md"
        + (f" envs=[{','.join(options['envs'])}]" if options["envs"] else "")
        + (f" sections=[{','.join(options['sections'])}]" if options["sections"] else "")
        + (f" compare={options['compare']}" if options["compare"] else ""))


@pytest.mark.parametrize(("source", "name"), BENCH_BLOCKS)
def test_benchmark_block_matches_the_committed_rows(source, name):
    builders, rows = BENCHMARKS[source]
    assert read_block(RESULTS_MD, name, source=source) == builders[name](rows()), (
        f"RESULTS.md block {name!r} is stale: run python -m benchmarks.{source} report --results-md RESULTS.md")


def test_splice_block_replaces_only_the_block(tmp_path):
    name = blocks.block_name(profile="quick", envs=["A"])
    begin, end = blocks.block_markers(name)
    path = tmp_path / "R.md"
    path.write_text(f"intro\n{begin}\nold\n{end}\noutro\n")
    blocks.splice_block(path, name, "new 1\nnew 2\n")
    assert path.read_text() == f"intro\n{begin}\nnew 1\nnew 2\n{end}\noutro\n"
    assert blocks.read_block(path, name) == "new 1\nnew 2\n"
    path.write_text("no markers\n")
    with pytest.raises(ValueError, match="exactly one"):
        blocks.splice_block(path, name, "x")


@pytest.mark.parametrize("bench", [bench_stage2_regime, bench_stage2_game])
def test_stage2_diagnosis_blocks_match_their_rows(bench):
    """Every block of the Stage II diagnosis's benchmarks in stage2_diagnosis.md is what its report makes."""
    path = ROOT / "benchmarks" / "results" / "stage2_diagnosis.md"
    for name, build in bench.RESULTS_MD_BLOCKS.items():
        assert read_block(path, name, source=bench.BLOCK_SOURCE) == build(bench.read_rows()), (
            f"{path.name} block {name!r} is stale: run python -m benchmarks.{bench.BLOCK_SOURCE} report "
            "--results-md benchmarks/results/stage2_diagnosis.md")


def test_every_block_of_results_md_is_checked():
    sources = set(re.findall(r"<!-- BEGIN ([^:]+): ", RESULTS_MD.read_text()))
    unchecked = sources - {blocks.BLOCK_SOURCE, *BENCHMARKS}
    assert not unchecked, f"RESULTS.md holds blocks of {sorted(unchecked)}, which this test does not rebuild"
    for source, (builders, _) in BENCHMARKS.items():  # `report --results-md RESULTS.md` splices every block it has
        missing = [name for name in builders if f"<!-- BEGIN {source}: {name} -->" not in RESULTS_MD.read_text()]
        assert not missing, f"RESULTS.md lacks the {source} blocks {missing}; its report --results-md would fail"


# ---------------------------------------------------------------------------------------------------------------
# Prose numbers: a measured figure lives in a generated block, never in the sentences around it.

#: A number that reads as a measurement: a decimal (``0.39``, ``.5``), a percentage (``25%``), a ratio (``1.8×``,
#: ``2x``), scientific notation (``5e-3``, ``2·10⁴``), a fraction (``4/5``) or a spread (``±``).
MEASURED = re.compile(r"(?<![\w.])(?:\d+(?:\.\d+)?\s?(?:%|×|x\b)|\d*\.\d+|\d+(?:\.\d+)?e[-+]?\d+|\d+·\d+|\d+/\d+)|±")
BLOCK = re.compile(r"<!-- BEGIN ([^:]+): (.+?) -->.*?<!-- END \1: \2 -->", re.S)
FENCE = re.compile(r"^```.*?^```", re.S | re.M)
#: Inline code, which may wrap onto the next line of its paragraph (but not past a blank line).
CODE = re.compile(r"`(?:[^`\n]|\n(?![ \t]*\n))*`")


def prose_numbers(text: str) -> list[tuple[int, str, list[str]]]:
    """``(line number, line, numbers)`` for each line of Markdown ``text`` whose prose quotes a measured number.

    Left out: generated blocks (``<!-- BEGIN src: name -->`` to its ``END``), code fences, inline code (a command
    or a config value in backticks), HTML comments and a paper's claim, quoted as a paragraph of ``>`` lines whose
    first line opens with ``> **Claim``. Integers are prose (N = 10, seed 4, lag 2, 24 lines, a date).

    Examples:
        >>> prose_numbers("C2L wins at N = 30.\\nIts error is 0.39 lower (`lr=3e-4`).\\n")
        [(2, 'Its error is 0.39 lower (`lr=3e-4`).', ['0.39'])]
    """
    blank = lambda match: "\n" * match.group(0).count("\n")  # noqa: E731  (keeps the line numbers)
    original = text.splitlines()
    text = CODE.sub(blank, FENCE.sub(blank, BLOCK.sub(blank, text)))
    found, claim = [], False
    for number, line in enumerate(text.splitlines(), 1):
        if line.startswith(">"):
            claim = claim or line.startswith("> **Claim")
            if claim:
                continue
        else:
            claim = False
        prose = re.sub(r"<!--.*?-->", "", line)
        hits = MEASURED.findall(prose)
        if hits:
            found.append((number, original[number - 1], hits))
    return found


def test_results_md_prose_quotes_no_measured_number():
    stray = prose_numbers(RESULTS_MD.read_text())
    assert not stray, "RESULTS.md quotes measured numbers outside its generated blocks:\n" + "\n".join(
        f"  line {n}: {hits} in {line.strip()!r}" for n, line, hits in stray) + (
        "\nA number in prose can drift from the rows. Move it into a generated block (a table or verdict line that a "
        "report script builds from the rows: c2l_rl/experiments/results/claims.py, a benchmark's RESULTS_MD_BLOCKS), "
        "or say it without the number. A command or config value goes in backticks; a paper's claim in a "
        "'> **Claim' quote.")


def test_prose_numbers_finds_a_stray_number_and_only_that():
    text = ("# Title, 2026-12-22\n"
            "Stage I picks lag 2 in 24 of 25 cells at N = 10.\n"            # integers: prose
            "C2L is 0.39 above DoubIL, 1.8× BC's cost, in 25% of pairs.\n"  # three measured numbers
            "Run `python recipes/plot_results.py profile=full` (lr `3e-4`), `python bench.py\n--alpha 0.05`.\n"
            "<!-- BEGIN bench_x: table -->\n| a | 0.5 ± 0.1 |\n<!-- END bench_x: table -->\n"
            "```bash\nnice -n 10 python bench.py --alpha 0.05\n```\n"
            "> **Claim (the paper)**: accuracy above 80%,\n> above 90% on control.\n\n"
            "> A quote that is not a claim: 0.7\n"
            "Wins 4/5 pairs, 5e-3 decay, 2·10⁴ steps, ± the noise.\n")
    assert prose_numbers(text) == [
        (3, "C2L is 0.39 above DoubIL, 1.8× BC's cost, in 25% of pairs.", ["0.39", "1.8×", "25%"]),
        (15, "> A quote that is not a claim: 0.7", ["0.7"]),
        (16, "Wins 4/5 pairs, 5e-3 decay, 2·10⁴ steps, ± the noise.", ["4/5", "5e-3", "2·10", "±"])]


def test_results_md_is_a_document_of_at_most_500_lines():
    lines = len(RESULTS_MD.read_text().splitlines())
    assert lines <= 500, (f"RESULTS.md has {lines} lines: keep the current table of each experiment and drop the "
                          "superseded one (git keeps it); detail goes to `plot_results.py tables=FILE`")


README = ROOT / "README.md"


def _section(text: str, heading: str) -> str:
    start = text.index(heading)
    rest = text[start + len(heading):]
    end = re.search(r"^## ", rest, re.M)
    return rest[:end.start()] if end else rest


def _anchor(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_readme_what_we_measured_points_into_results_md():
    section = _section(README.read_text(), "## What we measured")
    assert len(section.strip().splitlines()) <= 15, "README's 'What we measured' is a pointer of <= 15 lines"
    assert not prose_numbers(section), f"README's 'What we measured' quotes numbers: {prose_numbers(section)}"


def test_readme_links_into_results_md_resolve():
    anchors = {_anchor(h) for h in re.findall(r"^#+ (.+)$", FENCE.sub("", RESULTS_MD.read_text()), re.M)}
    links = re.findall(r"RESULTS\.md#([\w-]+)", README.read_text())
    assert links, "README links no section of RESULTS.md"
    assert not [a for a in links if a not in anchors], f"README links missing RESULTS.md sections: " \
        f"{[a for a in links if a not in anchors]} (headings: {sorted(anchors)})"
