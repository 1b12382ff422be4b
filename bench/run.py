"""Run every benchmark script (bench/bench_*.py) and print one table of their figures.

Each script writes bench/results/<name>.json; extra arguments (e.g. --quick) are passed on.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

BENCH = Path(__file__).resolve().parent


def _rows(data, prefix=""):
    """Flatten a result file into (metric, value, target, ok) rows."""
    if isinstance(data, dict) and "figures" in data:
        for f in data["figures"]:
            value = f.get("value")
            unit = f.get("unit", "")
            yield (
                f"{prefix}{f.get('metric')}",
                f"{value} {unit}".strip(),
                str(f.get("target", "")),
                f.get("ok"),
            )
        return
    if isinstance(data, dict):
        for key, value in data.items():
            if isinstance(value, dict | list) and not (
                isinstance(value, list)
                and len(value) <= 4
                and all(isinstance(v, int | float) for v in value)
            ):
                yield from _rows(value, f"{prefix}{key}.")
            else:
                yield (f"{prefix}{key}", str(value), "", None)
    elif isinstance(data, list):
        for i, value in enumerate(data[:10]):
            yield from _rows(value, f"{prefix}{i}.")


def main() -> int:
    console = Console()
    extra = sys.argv[1:]
    scripts = sorted(BENCH.glob("bench_*.py"))
    failed = []
    for script in scripts:
        console.rule(script.name)
        t0 = time.perf_counter()
        code = subprocess.call([sys.executable, str(script), *extra])
        console.print(f"{script.name}: exit {code} in {time.perf_counter() - t0:.1f} s")
        if code:
            failed.append(script.name)
    table = Table(title="trailmap benchmarks")
    for col in ("benchmark", "figure", "value", "target", "met"):
        table.add_column(col)
    for result in sorted((BENCH / "results").glob("*.json")):
        data = json.loads(result.read_text())
        for metric, value, target, ok in _rows(data):
            table.add_row(
                result.stem,
                metric,
                value,
                target,
                "" if ok is None else ("yes" if ok else "[red]no[/]"),
            )
    console.print(table)
    if failed:
        console.print(f"[red]failed:[/] {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
