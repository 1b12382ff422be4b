"""The console table the benchmarks print their figures in (figure, value, target, met)."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table


def print_figures(title: str, figures: list[dict]) -> None:
    """``figures``: dicts of metric, value and optionally unit, target and ok."""
    table = Table(title=title)
    for col in ("figure", "value", "target", "ok"):
        table.add_column(col)
    for f in figures:
        ok = f.get("ok")
        table.add_row(f["metric"], f"{f['value']} {f.get('unit', '')}", str(f.get("target", "")),
                      "" if ok is None else ("yes" if ok else "[red]no[/]"))
    Console().print(table)
