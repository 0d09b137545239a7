"""Markdown tables of the reports (table.md of an evaluation, Table I of `cfgdp paper`): a
column or row per metric the task declares (tasks/base.Metric)."""

from __future__ import annotations

from typing import Iterable, Sequence


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    """The lines of a markdown table: the header, the separator, one line per row of cells."""
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    return lines + ["| " + " | ".join(r) + " |" for r in rows]


def format_value(x: float, pct: bool = False, unit: str = "") -> str:
    """A rate as a percentage with one decimal (pct), else the value with two decimals + unit."""
    return f"{100 * x:.1f} %" if pct else f"{x:.2f}{unit}"


def summary_cell(entry: dict, pct: bool = False, unit: str = "", seeds: int = 1) -> str:
    """One cell of a summary entry (metrics.summarize / summarize_seeds): the value and its 95 %
    interval; with several seeds also the t interval and the range over seeds."""
    if entry.get("value") is None:
        return "n/a"
    f = lambda x: format_value(x, pct, unit)  # noqa: E731
    c = f"{f(entry['value'])} [{f(entry['lo'])}, {f(entry['hi'])}]"
    if seeds > 1 and entry.get("t_lo") is not None:
        c += f" t [{f(entry['t_lo'])}, {f(entry['t_hi'])}]"
    if seeds > 1:
        c += f" (seeds {f(entry['seed_min'])}-{f(entry['seed_max'])})"
    return c


def metrics_table(table: dict, metrics: Sequence, seeds: int = 1, first: str = "policy") -> list[str]:
    """Table I's lines: a row per label of `table` (label -> summary), a column per declared
    metric with Metric.table (its short name)."""
    cols = [m for m in metrics if m.table]
    rows = [[label, *(summary_cell(row[m.key], m.is_rate, m.unit, seeds) for m in cols)]
            for label, row in table.items()]
    return markdown_table([first, *(m.column for m in cols)], rows)
