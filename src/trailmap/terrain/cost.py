"""Geometric cost Cg from the terrain height above ground, and per-cell threshold statistics."""

from __future__ import annotations

import numpy as np

from trailmap.terrain.params import CostParams


def geometric_cost(height, cost_params: CostParams | None = None) -> np.ndarray:
    """Cg in [0, 1] from the height above the local ground ``height`` (m, the terrain intensity).

    ``linear``: clip(h / threshold, 0, 1); ``step``: 1 where h > threshold, else 0.
    NaN heights give NaN (unknown), never a silent 0.
    """
    p = cost_params or CostParams()
    h = np.asarray(height, dtype=np.float64)
    if p.mode == "linear":
        return np.clip(h / p.threshold, 0.0, 1.0)
    out = (h > p.threshold).astype(np.float64)
    out[np.isnan(h)] = np.nan
    return out


def fraction_above_per_cell(
    points: np.ndarray,
    height: np.ndarray,
    threshold: float,
    cell_size: float = 0.2,
    origin_xy=(0.0, 0.0),
) -> dict[tuple[int, int], float]:
    """Fraction of terrain points with height > ``threshold`` per horizontal cell.

    Cells are ``cell_size`` squares (m) of the map frame whose centres lie at
    ``origin_xy + k * cell_size``; returns {(kx, ky): fraction}. The per-cell check of
    terrain.md §12 item 16 (CMU planner's 0.15 m rule vs the paper's 0.1 m).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    h = np.asarray(height, dtype=np.float64).reshape(-1)
    if len(pts) == 0:
        return {}
    ij = np.floor((pts[:, :2] - np.asarray(origin_xy)) / cell_size + 0.5).astype(np.int64)
    cells, inv = np.unique(ij, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    n = np.bincount(inv, minlength=len(cells))
    above = np.bincount(inv, weights=(h > threshold).astype(np.float64), minlength=len(cells))
    return {(int(a), int(b)): float(f) for (a, b), f in zip(cells, above / n, strict=True)}
