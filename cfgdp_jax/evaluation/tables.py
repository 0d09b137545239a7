"""Markdown tables of the reports (table.md of an evaluation, Table I of `cfgdp paper`)."""

from __future__ import annotations

from typing import Iterable, Sequence


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    """The lines of a markdown table: the header, the separator, one line per row of cells."""
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    return lines + ["| " + " | ".join(r) + " |" for r in rows]


def format_value(x: float, pct: bool = False, unit: str = "") -> str:
    """A rate as a percentage with one decimal (pct), else the value with two decimals + unit."""
    return f"{100 * x:.1f} %" if pct else f"{x:.2f}{unit}"
