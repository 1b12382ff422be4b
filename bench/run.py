"""Run every benchmark script (bench/bench_*.py), print one table of their figures and rewrite
each benchmark's table in docs/performance.md (between ``<!-- bench:NAME -->`` markers).

Each script writes bench/results/<name>.json; extra arguments (e.g. --quick) are passed on.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

BENCH = Path(__file__).resolve().parent
DOCS = BENCH.parent / "docs" / "performance.md"


def machine() -> str:
    """'N-core <CPU model>, load L' of this machine (the load before the benchmarks ran)."""
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = " " + line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()}-core{model}, load {os.getloadavg()[0]:.1f}"


def markdown_table(data) -> str:
    """A result file's figures as a Markdown table (figure, value, target, met)."""
    lines = ["| figure | value | target | met |", "| --- | --- | --- | --- |"]
    for metric, value, target, ok in _rows(data):
        met = "" if ok is None else ("yes" if ok else "**no**")
        cells = (str(c).replace("|", "\\|") for c in (metric, value, target, met))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def update_docs(docs: Path, results: dict[str, object], where: str) -> list[str]:
    """Replace the table of each benchmark in ``results`` in ``docs``; the names updated."""
    text = docs.read_text()
    done = []
    for name, data in results.items():
        tag = re.escape(name)
        block = re.compile(rf"(<!-- bench:{tag} -->\n).*?(<!-- /bench:{tag} -->)", re.S)
        body = f"Measured on a {where} by `make bench`:\n\n{markdown_table(data)}\n"
        text, n = block.subn(lambda m, body=body: m.group(1) + body + m.group(2), text)
        if n:
            done.append(name)
    docs.write_text(text)
    return done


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
    where = machine()
    scripts = sorted(BENCH.glob("bench_*.py"))
    started = time.time()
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
    fresh = {}
    for result in sorted((BENCH / "results").glob("*.json")):
        data = json.loads(result.read_text())
        if result.stat().st_mtime >= started:
            fresh[result.stem] = data
        for metric, value, target, ok in _rows(data):
            table.add_row(
                result.stem,
                metric,
                value,
                target,
                "" if ok is None else ("yes" if ok else "[red]no[/]"),
            )
    console.print(table)
    if DOCS.is_file():
        done = update_docs(DOCS, fresh, where)
        console.print(f"{DOCS}: tables of {', '.join(done) or 'no benchmark'} rewritten")
    if failed:
        console.print(f"[red]failed:[/] {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
