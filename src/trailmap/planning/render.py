"""Top-down PNG of a plan: the map (traversability or class colours), the RRT* tree, the path,
numbered waypoints, start, goal, and a white footer that explains the picture: a metres scale
bar, the map frame's axes and extent, and a legend (class colours, or the traversability colour
bar; the plan's path, tree, waypoints, start and goal). cv2 only (Hershey fonts).

Image axes: x (map frame, east) to the right, y (north) up; one pixel is ``resolution_m`` metres
(default: :func:`auto_resolution`, about 1200 px along the longer side).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from trailmap.classes import CLASS_NAMES, color_lut_rgb
from trailmap.fileio import atomic_write_bytes

__all__ = ["auto_resolution", "render_plan", "render_plan_png", "traversability_lut_bgr"]

_BACKGROUND = (235, 235, 235)
_TREE = (150, 150, 150)
_PATH = (200, 60, 0)  # BGR: strong blue
_START = (0, 160, 0)
_GOAL = (160, 0, 200)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_SHIFT = 4  # sub-pixel bits for cv2 drawing


def traversability_lut_bgr() -> np.ndarray:
    """(256, 3) uint8 BGR colours for T = i / 255: dark red at 0, red -> yellow -> green."""
    t = np.linspace(0.0, 1.0, 256)
    stops_t = np.array([0.0, 0.01, 0.5, 1.0])
    stops_rgb = np.array([[90, 20, 20], [215, 48, 39], [250, 210, 60], [30, 150, 60]], float)
    rgb = np.stack([np.interp(t, stops_t, stops_rgb[:, i]) for i in range(3)], axis=1)
    return np.round(rgb[:, ::-1]).astype(np.uint8)


def auto_resolution(extent_m: float, side_px: int = 1200) -> float:
    """Metres per pixel that give about ``side_px`` pixels along the longer side of a map
    ``extent_m`` across (never finer than 1 cm)."""
    return max(0.01, float(extent_m) / side_px)


def _nice_length(target_m: float) -> float:
    if target_m <= 0:
        return 1.0
    e = 10.0 ** math.floor(math.log10(target_m))
    for m in (5.0, 2.0, 1.0):
        if m * e <= target_m:
            return m * e
    return e


def render_plan_png(
    out_path: str | os.PathLike | None,
    points: np.ndarray,
    *,
    traversability: np.ndarray | None = None,
    labels: np.ndarray | None = None,
    colour_by: Literal["traversability", "labels"] = "traversability",
    tree_vertices: np.ndarray | None = None,
    tree_parents: np.ndarray | None = None,
    path: np.ndarray | None = None,
    waypoints: np.ndarray | None = None,
    start: np.ndarray | None = None,
    goal: np.ndarray | None = None,
    resolution_m: float | None = None,
    margin_m: float = 2.0,
    max_side_px: int = 4000,
    weight: float | None = None,
) -> np.ndarray:
    """Draw the plan top-down and write it to ``out_path`` (PNG, atomically; None: don't write).

    ``points`` (N, 3) map frame, metres, coloured by ``traversability`` (N,) in [0, 1] (lowest T
    per pixel) or by class ``labels`` (N,) (top-most point per pixel). The tree is
    ``tree_vertices`` (M, 3) with ``tree_parents`` (M,) (-1 at the root), drawn in thin grey;
    ``path`` (K, 3) thick; ``waypoints`` (W, 3) numbered from 1. ``resolution_m`` is metres per
    pixel (None: :func:`auto_resolution` of the extent), coarsened if the image would exceed
    ``max_side_px``; a white footer below the map holds the scale bar, the axes and the legend
    (``weight``: the w the traversability colours are at, named in the colour bar's title).
    Returns the BGR image (map rows first, then the footer).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    extras = [pts[:, :2]]
    for a in (path, waypoints, start, goal):
        if a is not None:
            extras.append(np.asarray(a, dtype=np.float64).reshape(-1, 3)[:, :2])
    allxy = np.concatenate(extras)
    if len(allxy) == 0:
        raise ValueError("nothing to render: no points")
    lo = allxy.min(axis=0) - margin_m
    hi = allxy.max(axis=0) + margin_m
    res = auto_resolution(float((hi - lo).max())) if resolution_m is None else float(resolution_m)
    if res <= 0:
        raise ValueError("resolution_m must be positive")
    res = max(res, float((hi - lo).max()) / max_side_px)
    w = int(math.ceil((hi[0] - lo[0]) / res)) + 1
    h = int(math.ceil((hi[1] - lo[1]) / res)) + 1

    def to_px(xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 3)[:, :2]
        return np.stack([(xy[:, 0] - lo[0]) / res, (hi[1] - xy[:, 1]) / res], axis=1)

    img = np.empty((h, w, 3), dtype=np.uint8)
    img[:] = _BACKGROUND
    if len(pts):
        _draw_map(img, pts, to_px, res, traversability, labels, colour_by)

    if tree_vertices is not None and tree_parents is not None and len(tree_vertices) > 1:
        par = np.asarray(tree_parents)
        child = np.flatnonzero(par >= 0)
        a = np.round(to_px(tree_vertices[par[child]]) * (1 << _SHIFT)).astype(np.int32)
        b = np.round(to_px(tree_vertices[child]) * (1 << _SHIFT)).astype(np.int32)
        segs = list(np.stack([a, b], axis=1))
        layer = img.copy()
        cv2.polylines(layer, segs, False, _TREE, 1, cv2.LINE_AA, _SHIFT)
        # a dense tree would hide the map: blend it in where it is drawn
        drawn = np.any(layer != img, axis=-1)
        img[drawn] = (0.35 * img[drawn] + 0.65 * layer[drawn]).astype(np.uint8)
    scale = max(1, round(min(w, h) / 500))
    if path is not None and len(path) > 1:
        pp = np.round(to_px(path) * (1 << _SHIFT)).astype(np.int32)
        cv2.polylines(img, [pp], False, _PATH, 3 * scale, cv2.LINE_AA, _SHIFT)
    if waypoints is not None and len(waypoints):
        _draw_waypoints(img, to_px(waypoints), scale)
    for pt, colour, tag in ((start, _START, "S"), (goal, _GOAL, "G")):
        if pt is None:
            continue
        q = to_px(pt)[0]
        c = (round(q[0]), round(q[1]))
        cv2.circle(img, c, 8 * scale, colour, -1, cv2.LINE_AA)
        cv2.circle(img, c, 8 * scale, (0, 0, 0), max(1, scale), cv2.LINE_AA)
        size, _ = cv2.getTextSize(tag, _FONT, 0.5 * scale, max(1, scale))
        org = (c[0] - size[0] // 2, c[1] + size[1] // 2)
        cv2.putText(img, tag, org, _FONT, 0.5 * scale, (255, 255, 255), max(1, scale), cv2.LINE_AA)
    items: list[tuple[str, tuple[int, int, int], str]] = []
    if tree_vertices is not None and tree_parents is not None and len(tree_vertices) > 1:
        items.append(("thin", _TREE, "RRT* tree"))
    if path is not None and len(path) > 1:
        items.append(("line", _PATH, "path"))
    if waypoints is not None and len(waypoints):
        items.append(("dot", (255, 255, 255), "waypoints (numbered)"))
    if start is not None:
        items.append(("disc", _START, "start S"))
    if goal is not None:
        items.append(("disc", _GOAL, "goal G"))
    footer = _footer(w, res, scale, lo, hi, colour_by, labels, items, weight)
    img = np.vstack([img, footer])
    if out_path is not None:
        _write_png(Path(out_path), img)
    return img


def _draw_map(img, pts, to_px, res, traversability, labels, colour_by) -> None:
    h, w = img.shape[:2]
    px = np.floor(to_px(pts)).astype(np.int64)
    np.clip(px[:, 0], 0, w - 1, out=px[:, 0])
    np.clip(px[:, 1], 0, h - 1, out=px[:, 1])
    flat = px[:, 1] * w + px[:, 0]
    if colour_by == "labels":
        if labels is None:
            raise ValueError("colour_by='labels' needs labels")
        lut = color_lut_rgb()[:, ::-1]
        order = np.lexsort((-pts[:, 2], flat))  # per pixel, top-most point first
        colours = lut[np.asarray(labels, dtype=np.int64)[order] & 0xFF]
    elif colour_by == "traversability":
        if traversability is None:
            raise ValueError("colour_by='traversability' needs traversability")
        t = np.clip(np.asarray(traversability, dtype=np.float64), 0.0, 1.0)
        order = np.lexsort((t, flat))  # per pixel, lowest T first
        colours = traversability_lut_bgr()[np.round(t[order] * 255).astype(np.int64)]
    else:
        raise ValueError(f"unknown colour_by {colour_by!r}")
    fo = flat[order]
    first = np.r_[True, fo[1:] != fo[:-1]]
    cells, colours = fo[first], colours[first]
    # paint each point's footprint (about half the point spacing) where nothing is yet
    # point spacing from the covered area: sqrt(area / N) on a 1 m grid (cells numbered
    # row by row: a 1-D key, as np.unique of rows sorts them as records, 50x slower)
    cell = np.floor(pts[:, :2]).astype(np.int64)
    cell -= cell.min(axis=0)
    area = len(np.unique(cell[:, 1] * (int(cell[:, 0].max()) + 1) + cell[:, 0]))
    spacing = math.sqrt(area / len(pts))
    r = min(8, int(math.ceil(0.5 * spacing / res)))
    flat_img = img.reshape(-1, 3)
    painted = np.zeros(h * w, dtype=bool)
    cu, cv_ = cells % w, cells // w
    offsets = sorted(
        ((dx, dy) for dx in range(-r, r + 1) for dy in range(-r, r + 1)),
        key=lambda o: o[0] * o[0] + o[1] * o[1],
    )
    for dx, dy in offsets:
        u, v = cu + dx, cv_ + dy
        ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        tgt = v[ok] * w + u[ok]
        free = ~painted[tgt]
        flat_img[tgt[free]] = colours[ok][free]
        painted[tgt[free]] = True


def _draw_waypoints(img: np.ndarray, q: np.ndarray, scale: int) -> None:
    """Small white dots numbered from 1; crowded labels are thinned to every n-th."""
    gaps = np.linalg.norm(np.diff(q, axis=0), axis=1) if len(q) > 1 else np.array([99.0])
    spacing = float(np.median(gaps))
    radius = int(max(2, min(4 * scale, 0.3 * spacing)))
    stride = max(1, math.ceil(18 * scale / max(spacing, 1e-6)))
    for i, p in enumerate(q, start=1):
        c = (round(p[0]), round(p[1]))
        cv2.circle(img, c, radius, (255, 255, 255), -1, cv2.LINE_AA)
        cv2.circle(img, c, radius, (0, 0, 0), 1, cv2.LINE_AA)
        if (i - 1) % stride and i != len(q):
            continue
        org = (c[0] + radius + 2, c[1] - radius - 2)
        cv2.putText(img, str(i), org, _FONT, 0.4 * scale, (255, 255, 255), 3 * scale, cv2.LINE_AA)
        cv2.putText(img, str(i), org, _FONT, 0.4 * scale, (0, 0, 0), scale, cv2.LINE_AA)


def _footer(w: int, res: float, scale: int, lo: np.ndarray, hi: np.ndarray, colour_by: str,
            labels: np.ndarray | None, items: list, weight: float | None) -> np.ndarray:
    """The white strip below the map: scale bar and axes, the map's colour key, the plan's
    elements; items flow into as many rows as the width needs."""
    row = 22 * scale
    fs, th = 0.42 * scale, max(1, scale)
    entries: list[tuple[str, object, str]] = []
    if colour_by == "labels":
        lut = color_lut_rgb()[:, ::-1]
        present = (set(np.unique(np.asarray(labels, dtype=np.int64) & 0xFF).tolist())
                   if labels is not None else set(range(len(CLASS_NAMES))))
        entries += [("box", tuple(int(c) for c in lut[i]), name)
                    for i, name in enumerate(CLASS_NAMES) if i in present]
    else:
        at = "" if weight is None else f" at w = {weight:g}"
        entries.append(("bar", None, f"traversability T{at}: 0 (impassable) .. 1"))
    entries += items
    rows: list[list[tuple[str, object, str, int]]] = [[]]
    x = 12 * scale
    for kind, colour, text in entries:
        swatch = (120 if kind == "bar" else 26) * scale
        width = swatch + 6 * scale + cv2.getTextSize(text, _FONT, fs, th)[0][0] + 18 * scale
        if rows[-1] and x + width > w:
            rows.append([])
            x = 12 * scale
        rows[-1].append((kind, colour, text, x))
        x += width
    footer = np.full((row * (len(rows) + 2) + 6 * scale, w, 3), 255, dtype=np.uint8)
    _draw_scale_bar(footer, res, scale, y0=row - 6 * scale)
    axes = (f"map frame (ENU): x east ->, y north ^; x {lo[0]:.1f} .. {hi[0]:.1f} m, "
            f"y {lo[1]:.1f} .. {hi[1]:.1f} m")
    cv2.putText(footer, axes, (12 * scale, 2 * row - 6 * scale), _FONT, fs, (60, 60, 60), th,
                cv2.LINE_AA)
    for r, entries_in_row in enumerate(rows):
        yc = (r + 2) * row + 4 * scale
        for kind, colour, text, x0 in entries_in_row:
            sw = (120 if kind == "bar" else 26) * scale
            _swatch(footer, kind, colour, x0, yc, sw, scale)
            cv2.putText(footer, text, (x0 + sw + 6 * scale, yc + 5 * scale), _FONT, fs,
                        (0, 0, 0), th, cv2.LINE_AA)
    return footer


def _swatch(img: np.ndarray, kind: str, colour, x0: int, yc: int, sw: int, scale: int) -> None:
    half = 7 * scale
    if kind == "box":
        cv2.rectangle(img, (x0, yc - half), (x0 + sw, yc + half), colour, -1)
        cv2.rectangle(img, (x0, yc - half), (x0 + sw, yc + half), (0, 0, 0), 1)
    elif kind == "bar":
        lut = traversability_lut_bgr()
        cols = lut[np.round(np.linspace(0, 255, sw)).astype(np.int64)]
        img[yc - half:yc + half, x0:x0 + sw] = cols[None, :, :]
        cv2.rectangle(img, (x0 - 1, yc - half - 1), (x0 + sw, yc + half), (0, 0, 0), 1)
    elif kind in ("line", "thin"):
        cv2.line(img, (x0, yc), (x0 + sw, yc), colour, (3 if kind == "line" else 1) * scale,
                 cv2.LINE_AA)
    elif kind in ("disc", "dot"):
        c = (x0 + sw // 2, yc)
        cv2.circle(img, c, (7 if kind == "disc" else 4) * scale, colour, -1, cv2.LINE_AA)
        cv2.circle(img, c, (7 if kind == "disc" else 4) * scale, (0, 0, 0), 1, cv2.LINE_AA)


def _draw_scale_bar(img: np.ndarray, res: float, scale: int, y0: int | None = None) -> None:
    """A black bar of a round number of metres with its label, at the left of row ``y0``
    (default: the bottom of ``img``)."""
    h, w = img.shape[:2]
    length_m = _nice_length(0.2 * w * res)
    n_px = max(1, round(length_m / res))
    x0, y0 = 12 * scale, (h - 10 * scale) if y0 is None else y0
    cv2.line(img, (x0, y0), (x0 + n_px, y0), (0, 0, 0), 2 * scale)
    for xe in (x0, x0 + n_px):
        cv2.line(img, (xe, y0 - 5 * scale), (xe, y0 + 3 * scale), (0, 0, 0), max(1, scale))
    label = f"{length_m:g} m"
    org = (x0 + n_px + 8 * scale, y0 + 4 * scale)
    cv2.putText(img, label, org, _FONT, 0.45 * scale, (0, 0, 0), max(1, scale), cv2.LINE_AA)


def _write_png(path: Path, img: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"could not encode a PNG for {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.tobytes())


def render_plan(
    out_path: str | os.PathLike | None,
    plan,
    schedule=None,
    *,
    colour_by: Literal["traversability", "labels"] = "traversability",
    draw_tree: bool = True,
    resolution_m: float | None = None,
    weight: float | None = None,
) -> np.ndarray:
    """:func:`render_plan_png` of a :class:`~trailmap.planning.rrt_star.PlanResult` (its
    planning map, tree, path, start and goal) and, if given, a
    :class:`~trailmap.planning.waypoints.WaypointSchedule`'s waypoints."""
    return render_plan_png(
        out_path,
        plan.map_points,
        traversability=plan.map_traversability,
        labels=plan.map_labels,
        colour_by=colour_by,
        tree_vertices=plan.tree_vertices if draw_tree else None,
        tree_parents=plan.tree_parents if draw_tree else None,
        path=plan.path,
        waypoints=None if schedule is None else schedule.points,
        start=plan.start,
        goal=plan.goal,
        resolution_m=resolution_m,
        weight=weight,
    )
