"""Procedural noise of the world: smooth value noise and tileable fractal textures in [0, 1]."""

from __future__ import annotations

import cv2
import numpy as np


def smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cells: int) -> np.ndarray:
    """Smooth value noise in [0, 1] of ``shape`` from a ``cells``-sized random lattice."""
    lattice = rng.random((cells + 1, cells + 1)).astype(np.float32)
    return cv2.resize(lattice, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC).clip(0, 1)


def tileable_textures(rng: np.random.Generator, count: int = 6, size: int = 256) -> np.ndarray:
    """Fractal noise tiles in [0, 1] that wrap around (sum of periodic octaves)."""
    out = np.zeros((count, size, size), np.float32)
    for c in range(count):
        acc = np.zeros((size, size), np.float32)
        amp, total = 1.0, 0.0
        for octave in (4, 8, 16, 32, 64):
            lattice = rng.random((octave, octave)).astype(np.float32)
            tiled = np.tile(lattice, (3, 3))
            up = cv2.resize(tiled, (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)
            acc += amp * up[size : 2 * size, size : 2 * size]
            total += amp
            amp *= 0.6
        acc /= total
        acc = (acc - acc.min()) / max(float(acc.max() - acc.min()), 1e-6)
        out[c] = acc
    return out

