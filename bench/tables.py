"""Markdown tables, the one way every bench report writes them: ``| a | b |`` rows under a
``|---|---|`` rule. Cells are formatted by the caller (bench.report.fmt and friends); a ``|``
inside a cell is the caller's to escape."""

from __future__ import annotations

from typing import Any, Iterable, Sequence


def markdown_row(cells: Sequence[Any]) -> str:
    """One table line: ``| c1 | c2 | ... |`` (each cell through str)."""
    return "| " + " | ".join(str(c) for c in cells) + " |"


def markdown_table(header: Sequence[Any], rows: Iterable[Sequence[Any]]) -> list[str]:
    """The header line, its rule and one line per row, as a list of lines (no blank line around
    them, so callers place the table among their own lines)."""
    return [markdown_row(header), "|" + "---|" * len(header), *(markdown_row(r) for r in rows)]
