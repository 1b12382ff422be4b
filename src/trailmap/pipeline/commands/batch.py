"""``trailmap batch``: many logs, one map each, on a task pool (local processes or Ray).

Each log is one task: its whole stage graph, run by a local executor in whichever process the
pool placed it (:mod:`trailmap.pipeline.pools`), into ``<out>/<name>/`` (a map folder, ``name``
from the log's file name). The tasks share one stage cache (a shared folder on a cluster: its
entries are content-keyed and written under per-entry writer locks, so two tasks of the same
log wait for each other and give identical maps). A log that fails is reported with its reason
and the batch goes on; a rerun builds again from the cache, so what was done is not redone.

The batch folder holds, beside the map folders, ``batch.csv`` / ``batch.md`` / ``batch.json``:
one row per log (status, the log's duration, map points, APE and map class accuracy where the
recording has ground truth, wall time, the host that built it, the map's content digest),
rewritten as each log finishes, so an interrupted batch leaves the rows of what it finished.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import socket
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from trailmap.config import PipelineConfig
from trailmap.errors import InputError, TrailmapError
from trailmap.fileio import atomic_write_bytes
from trailmap.pipeline import outputs
from trailmap.pipeline.cache import StageCache
from trailmap.pipeline.commands.build_map import build_map
from trailmap.pipeline.context import RunContext
from trailmap.pipeline.pools import LocalPool, TaskPool

__all__ = ["BatchResult", "BatchRow", "BatchTask", "batch", "build_one"]

SUMMARY_FILES = ("batch.csv", "batch.md", "batch.json")


@dataclass(frozen=True)
class BatchTask:
    """One log of a batch: where its map goes, the config, the shared cache folder (None: a
    throwaway cache of the task's own) and whether its branches run side by side."""

    name: str
    log: str
    out_dir: str
    config: PipelineConfig
    cache_root: str | None
    parallel: bool
    recover: bool = False


@dataclass(frozen=True)
class BatchRow:
    """What became of one log. ``status``: ``built`` (something computed), ``cached`` (all
    from the cache), ``failed`` (``reason`` says why), ``pending`` (not run yet). Durations
    in s, APE (registered, translation RMSE) in m, class accuracy as a share in [0, 1]."""

    name: str
    log: str
    status: str = "pending"
    reason: str = ""
    duration_s: float | None = None
    map_points: int | None = None
    ape_m: float | None = None
    map_class_accuracy: float | None = None
    wall_s: float | None = None
    host: str = ""
    map_digest: str = ""


@dataclass(frozen=True)
class BatchResult:
    """The rows of a batch (in the order of its logs), where it ran, the files written."""

    rows: list[BatchRow]
    executor: str
    wall_s: float
    files: list[Path]

    @property
    def failed(self) -> list[BatchRow]:
        return [r for r in self.rows if r.status == "failed"]


def _first_line(text: str) -> str:
    return text.strip().splitlines()[0] if text.strip() else ""


def build_one(task: BatchTask) -> BatchRow:
    """Build one log's map (a task of the pool); never raises for a log that cannot be
    built: the row says why."""
    t0 = time.perf_counter()
    row = BatchRow(task.name, task.log, host=f"{socket.gethostname()}:{os.getpid()}")
    try:  # as build-map: what a damaged log's run wrote to the cache is discarded
        with StageCache(task.cache_root) as cache:
            ctx = RunContext(task.config, cache, parallel=task.parallel, overwrite=True)
            result = build_map(ctx, task.log, task.out_dir, recover=task.recover)
    except TrailmapError as exc:
        return replace(row, status="failed", reason=_first_line(str(exc)),
                       wall_s=time.perf_counter() - t0)
    except Exception as exc:  # an unexpected failure of one log: said, the batch goes on
        where = traceback.extract_tb(exc.__traceback__)[-1]
        return replace(row, status="failed", wall_s=time.perf_counter() - t0,
                       reason=f"internal error {type(exc).__name__}: {_first_line(str(exc))} "
                              f"({Path(where.filename).name}:{where.lineno})")
    rep = result.report
    truth = rep.get("truth") or {}
    ape = ((truth.get("registered") or {}).get("ape_translation_m") or {}).get("rmse")
    acc = (truth.get("map_classes") or {}).get("accuracy")
    computed = sum(c.computed for c in result.counters.values())
    return replace(row, status="built" if computed else "cached",
                   duration_s=float(rep.get("duration_s") or 0.0),
                   map_points=int(rep["map_points"]), ape_m=ape, map_class_accuracy=acc,
                   wall_s=time.perf_counter() - t0, map_digest=result.map.digest())


def _fmt(v: Any, spec: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return format(v, spec)


def _markdown(rows: Sequence[BatchRow], executor: str) -> str:
    head = ["log", "status", "duration s", "map points", "APE m", "classes %", "wall s",
            "host", "reason"]
    lines = [f"# batch of {len(rows)} logs ({executor})", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        acc = None if r.map_class_accuracy is None else 100 * r.map_class_accuracy
        lines.append("| " + " | ".join([
            r.name, r.status, _fmt(r.duration_s, ".1f"), _fmt(r.map_points, "d"),
            _fmt(r.ape_m, ".3f"), _fmt(acc, ".1f"), _fmt(r.wall_s, ".1f"), r.host,
            r.reason.replace("|", "\\|")]) + " |")
    return "\n".join(lines) + "\n"


def write_summary(out: Path, rows: Sequence[BatchRow], executor: str,
                  extra: dict[str, Any]) -> list[Path]:
    """batch.csv, batch.md and batch.json in ``out``, each written atomically."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=[f.name for f in fields(BatchRow)])
    writer.writeheader()
    writer.writerows(asdict(r) for r in rows)
    body = outputs.strict_json({"executor": executor, "rows": [asdict(r) for r in rows],
                                **extra})
    files = {"batch.csv": buf.getvalue(), "batch.md": _markdown(rows, executor),
             "batch.json": json.dumps(body, indent=1) + "\n"}
    for name, text in files.items():
        atomic_write_bytes(out / name, text.encode())
    return [out / name for name in files]


def batch(
    config: PipelineConfig,
    logs: Sequence[str | Path],
    out_dir: str | Path,
    *,
    pool: TaskPool | None = None,
    cache_root: str | Path | None = None,
    cpus_per_log: float = 1.0,
    recover: bool = False,
    on_row: Callable[[BatchRow, int, int], None] | None = None,
) -> BatchResult:
    """Build the map of every log of ``logs`` into ``out_dir/<name>/`` on ``pool`` (default:
    this process), sharing the cache at ``cache_root`` (None: each log a throwaway cache);
    a log's branches run side by side when it has ``cpus_per_log`` >= 2. ``on_row(row, done,
    total)`` as each log finishes. The logs are checked (they exist, their format) before any
    work; ``out_dir`` is a new or empty folder or an earlier batch's (resumed)."""
    from trailmap.io.reader import detect_format

    t0 = time.perf_counter()
    paths = [Path(p) for p in logs]
    if not paths:
        raise InputError("give at least one log")
    for p in paths:
        detect_format(p)
    out = Path(out_dir)
    outputs.check_output_folder(out, "batch", overwrite=True)  # an earlier batch: resumed
    out.mkdir(parents=True, exist_ok=True)
    pool = pool or LocalPool(1)
    names = outputs.folder_names(paths, reserved=SUMMARY_FILES)
    root = None if cache_root is None else str(Path(cache_root).resolve())
    tasks = [BatchTask(n, str(p.resolve()), str((out / n).resolve()), config, root,
                       parallel=cpus_per_log >= 2, recover=recover)
             for n, p in zip(names, paths, strict=True)]
    rows = [BatchRow(t.name, t.log) for t in tasks]
    extra = {"cache": root, "cpus_per_log": cpus_per_log}
    write_summary(out, rows, pool.label, {**extra, "finished": False})
    done = 0

    def arrived(i: int, row: BatchRow) -> None:
        nonlocal done
        done += 1
        rows[i] = row
        write_summary(out, rows, pool.label, {**extra, "finished": False})
        if on_row is not None:
            on_row(row, done, len(rows))

    def lost(i: int, exc: BaseException) -> BatchRow:  # its worker died (after any retries)
        line = _first_line(str(exc))
        return replace(rows[i], status="failed",
                       reason=f"its worker died ({type(exc).__name__}{': ' if line else ''}"
                              f"{line[:200]})")

    rows = list(pool.map(build_one, tasks, on_result=arrived, on_error=lost))
    wall = time.perf_counter() - t0
    files = write_summary(out, rows, pool.label, {**extra, "finished": True, "wall_s": wall})
    return BatchResult(rows, pool.label, wall, files)
