"""Generated blocks in a hand-written Markdown file: tables a script rebuilds from rows, between two comments.

A block ``name`` written by ``source`` sits between ``<!-- BEGIN source: name -->`` and
``<!-- END source: name -->``; the rest of the file (the prose) is kept as it is, so a test can rebuild every
block from the committed rows and compare it character for character (``tests/test_results_md.py``).

Examples:
    >>> import pathlib, tempfile
    >>> from c2l_rl._markdown import block_markers, read_block, splice_block
    >>> tmp = tempfile.TemporaryDirectory()
    >>> path = pathlib.Path(tmp.name) / "R.md"
    >>> begin, end = block_markers("size", source="bench")
    >>> _ = path.write_text(f"prose\\n{begin}\\nold\\n{end}\\nmore prose\\n")
    >>> splice_block(path, "size", "| a |\\n", source="bench")
    >>> read_block(path, "size", source="bench")
    '| a |\\n'
    >>> tmp.cleanup()
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

__all__ = ["block_markers", "read_block", "report_blocks", "splice_block"]


def block_markers(name: str, *, source: str) -> tuple[str, str]:
    """The HTML comments that delimit the block ``name`` that ``source`` generates."""
    for label, value in (("block name", name), ("source", source)):
        if not isinstance(value, str) or not value or "-->" in value or "\n" in value:
            raise ValueError(f"a {label} must be a non-empty single line without '-->', got {value!r}.")
    if ":" in source:
        raise ValueError(f"a source must not contain ':', got {source!r}.")
    return f"<!-- BEGIN {source}: {name} -->", f"<!-- END {source}: {name} -->"


def read_block(path: Path, name: str, *, source: str) -> str:
    """The text between the markers of block ``name`` in ``path`` (see :func:`splice_block`).

    Raises:
        ValueError: unless ``path`` holds exactly one begin marker followed by one end marker.
    """
    text = Path(path).read_text()
    begin, end = _checked_markers(text, path, name, source)
    return text[text.index(begin) + len(begin):text.index(end)].strip("\n") + "\n"


def _checked_markers(text: str, path: Path, name: str, source: str) -> tuple[str, str]:
    begin, end = block_markers(name, source=source)
    if text.count(begin) != 1 or text.count(end) != 1 or text.index(begin) > text.index(end):
        raise ValueError(f"{path} must hold exactly one '{begin}' followed by one '{end}'.")
    return begin, end


def splice_block(path: Path, name: str, content: str, *, source: str) -> None:
    """Replaces the block ``name`` of the Markdown file ``path`` with ``content``, keeping the rest of the file."""
    text = Path(path).read_text()
    begin, end = _checked_markers(text, path, name, source)
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    Path(path).write_text(f"{head}{begin}\n{content.strip(chr(10))}\n{end}{tail}")


def report_blocks(rows: Sequence, builders: Mapping[str, Callable[[Sequence], str]], *, source: str,
                  results_md: Path | str | None = None) -> None:
    """Prints every block ``builders[name](rows)``; with ``results_md``, also splices each into that file.

    A benchmark's ``report`` mode: ``builders`` maps a block name to the function that makes its Markdown from
    the benchmark's rows, ``source`` is the benchmark's block source (see :func:`splice_block`).
    """
    blocks = {name: build(rows) for name, build in builders.items()}
    for content in blocks.values():
        print(content)
    if results_md:
        for name, content in blocks.items():
            splice_block(Path(results_md), name, content, source=source)
        print(f"rebuilt the {source} blocks of {results_md}")
