"""The sweep folder of ``trailmap sweep-weights`` (written as a whole, swapped into place):
``sweep.csv`` (one row per run), ``table.md`` (Table I's layout), ``sweep.json`` (every figure,
seeds, versions and the config), ``metrics.png`` (each metric against w with error bars, the
paper's values beside ours where the route is one of its two) and ``paths.png`` (the map with
every driven path coloured by w). A sweep over several recordings writes one such folder per
recording, named after it, and beside them the combined ``table.md`` (Table I's layout with a
column group per recording, then all recordings pooled), ``sweep.csv`` (every run, with its
recording) and ``sweep.json``."""

from __future__ import annotations

import csv
import io
import math
import platform
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from trailmap import __version__
from trailmap.evaluation.plots import sweep_metrics_png
from trailmap.evaluation.sweep import (
    PAPER_TABLE_I,
    SweepRun,
    SweepSummary,
    markdown_table,
    summarise,
)
from trailmap.types import TraversabilityMap

__all__ = ["SweepResult", "write_sweep_folder", "write_sweeps_folder"]


@dataclass(frozen=True)
class SweepResult:
    """The runs of a sweep, their summaries per w, Table I as Markdown, the files written."""

    runs: list[SweepRun]
    summaries: list[SweepSummary]
    table: str
    files: list[Path]


def _csv(runs: Sequence[SweepRun]) -> str:
    buf = io.StringIO()
    rows = [r.row() for r in runs]
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


_W_COLOURS = [(150, 30, 30), (0, 120, 255), (160, 0, 160), (0, 0, 0), (200, 200, 0),
              (90, 90, 90)]  # BGR, one per weight (cycled)


def _png(path: Path, img: np.ndarray) -> None:
    import cv2

    from trailmap.fileio import atomic_write_bytes

    atomic_write_bytes(path, cv2.imencode(".png", img)[1].tobytes())


def _colour(i: int) -> tuple[int, int, int]:
    return _W_COLOURS[i % len(_W_COLOURS)]


def _paths_png(path: Path, tmap: TraversabilityMap, runs: Sequence[SweepRun],
               spec) -> None:
    """Top-down map (T at the map's w) with every driven path coloured by its w, a legend
    band above it and the map's scale bar below."""
    import cv2

    from trailmap.planning.render import render_plan_png

    pts = np.asarray(tmap.points)
    ends = np.array([spec.start, spec.goal], np.float64)
    allxy = np.concatenate([pts[:, :2], ends[:, :2]])
    margin, max_side = 2.0, 4000
    extent = float(np.ptp(allxy, axis=0).max())
    res = min(0.1, max(0.02, extent / 800.0))  # as the map pictures: small maps, finer pixels
    img = render_plan_png(None, pts, traversability=tmap.traversability(),
                          colour_by="traversability", start=ends[0], goal=ends[1],
                          resolution_m=res, margin_m=margin, max_side_px=max_side)
    lo = allxy.min(axis=0) - margin
    hi = allxy.max(axis=0) + margin
    res = max(res, float((hi - lo).max()) / max_side)
    h = int(math.ceil((hi[1] - lo[1]) / res)) + 1
    order = {w: i for i, w in enumerate(spec.weights)}
    for r in runs:
        if r.path_xy:
            xy = np.asarray(r.path_xy)
            q = np.stack([(xy[:, 0] - lo[0]) / res, (h - 1) - (xy[:, 1] - lo[1]) / res], 1)
            cv2.polylines(img, [np.round(q).astype(np.int32)], False,
                          _colour(order[r.weight]), 2, cv2.LINE_AA)
    band = np.full((22 * len(spec.weights) + 34, max(img.shape[1], 260), 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(band, f"driven paths, route {spec.route}", (10, 20), font, 0.5, (0, 0, 0), 1,
                cv2.LINE_AA)
    for i, w in enumerate(spec.weights):
        y = 40 + 22 * i
        cv2.line(band, (10, y), (44, y), _colour(i), 3)
        cv2.putText(band, f"w = {w:g}", (52, y + 5), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    if img.shape[1] < band.shape[1]:
        img = np.pad(img, ((0, 0), (0, band.shape[1] - img.shape[1]), (0, 0)),
                     constant_values=255)
    _png(path, np.vstack([band, img]))


def write_sweep_folder(out_dir: Path, runs: list[SweepRun], tmap: TraversabilityMap, spec,
                       config, extra: dict[str, Any], overwrite: bool = False) -> SweepResult:
    """Write the sweep folder (see the module docstring) in one atomic swap."""
    from trailmap.fileio import write_json
    from trailmap.pipeline import outputs

    summaries = summarise(runs)
    table = markdown_table(summaries)
    names = ["sweep.csv", "table.md", "sweep.json", "metrics.png", "paths.png"]

    def write(tmp: Path) -> None:
        (tmp / "sweep.csv").write_text(_csv(runs))
        truth = runs[0].truth if runs and runs[0].truth else "map labels"
        (tmp / "table.md").write_text(
            f"# weight sweep: route {spec.route}, {spec.runs} runs per w (judged on {truth})"
            f"\n\n{table}")
        write_json(tmp / "sweep.json", outputs.strict_json({
            "trailmap_version": __version__, "python": platform.python_version(),
            "spec": asdict(spec), "runs": [r.row() for r in runs],
            "summaries": [asdict(s) for s in summaries],
            "config": config.model_dump(mode="json"), **extra,
        }))
        (tmp / "metrics.png").write_bytes(
            sweep_metrics_png(summaries, spec.route, PAPER_TABLE_I.get(spec.route)))
        _paths_png(tmp / "paths.png", tmap, runs, spec)

    outputs.write_staged(out_dir, "sweep", write, overwrite)
    return SweepResult(runs, summaries, table, [out_dir / n for n in names])


def write_sweeps_folder(out_dir: Path, items: Sequence[tuple[str, str, TraversabilityMap, Any,
                                                             list[SweepRun]]],
                        config, extra: dict[str, Any], overwrite: bool = False) -> SweepResult:
    """The folder of a sweep over several recordings (see the module docstring), in one atomic
    swap; ``items``: (name, recording or map path, map, spec, runs) per recording. Returns the
    combined result (each run's ``route`` is its recording's name)."""
    from trailmap.fileio import write_json
    from trailmap.pipeline import outputs

    combined = [replace(r, route=name) for name, _src, _m, _spec, runs in items for r in runs]
    summaries = summarise(combined)
    pooled = summarise(replace(r, route="all") for r in combined)
    table = markdown_table(summaries)
    names = ["sweep.csv", "table.md", "sweep.json"]

    def write(tmp: Path) -> None:
        for name, source, tmap, spec, runs in items:
            write_sweep_folder(tmp / name, runs, tmap, spec, config,
                               {"log_or_map": source, **extra})
        rows = [{"recording": name, **r.row()}
                for name, _src, _m, _spec, runs in items for r in runs]
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
        (tmp / "sweep.csv").write_text(buf.getvalue())
        (tmp / "table.md").write_text(
            f"# weight sweep over {len(items)} recordings (a column group per recording)\n\n"
            f"{table}\n## all recordings pooled\n\n{markdown_table(pooled)}")
        write_json(tmp / "sweep.json", outputs.strict_json({
            "trailmap_version": __version__, "python": platform.python_version(),
            "recordings": {name: {"log_or_map": src, "spec": asdict(spec)}
                           for name, src, _m, spec, _r in items},
            "runs": rows, "summaries": [asdict(s) for s in summaries],
            "pooled": [asdict(s) for s in pooled],
            "config": config.model_dump(mode="json"), **extra,
        }))

    outputs.write_staged(out_dir, "sweep", write, overwrite)
    return SweepResult(combined, summaries, table,
                       [out_dir / n for n in names] + [out_dir / n for n, *_r in items])
