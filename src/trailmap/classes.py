"""The paper's eight semantic trail classes, their ids and display colours."""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class TrailClass(IntEnum):
    """Semantic class ids used in label images, clouds and rasters (255 = unknown)."""

    GRASS = 0
    ROCK = 1
    TRAIL = 2
    ROOT = 3
    STRUCTURE = 4
    TREE_TRUNK = 5
    VEGETATION = 6
    ROUGH_TRAIL = 7
    UNKNOWN = 255


NUM_CLASSES = 8
UNKNOWN = int(TrailClass.UNKNOWN)

CLASS_NAMES: tuple[str, ...] = (
    "grass",
    "rock",
    "trail",
    "root",
    "structure",
    "tree_trunk",
    "vegetation",
    "rough_trail",
)

# Display colours (RGB, 0-255), the paper's palette; index 255 -> grey.
CLASS_COLORS_RGB: dict[int, tuple[int, int, int]] = {
    0: (230, 210, 40),  # grass: yellow
    1: (245, 140, 30),  # rock: orange
    2: (40, 180, 60),  # trail: green
    3: (40, 90, 230),  # root: blue
    4: (40, 220, 230),  # structure: cyan
    5: (130, 80, 40),  # tree trunk: brown
    6: (150, 60, 190),  # vegetation: purple
    7: (240, 120, 190),  # rough trail: pink
    255: (128, 128, 128),  # unknown: grey
}

# Majority votes over labels (voxel and map-cell labelling): one vote slot per class, then one
# shared by unknown (255) and every unexpected id; being last, it loses ties (argmax).
NUM_VOTES = NUM_CLASSES + 1
"""Vote slots: the eight classes, then unknown."""
VOTE_INDEX = np.full(256, NUM_CLASSES, dtype=np.int64)
"""(256,) int64: label id (uint8) -> vote slot 0..NUM_VOTES - 1 (unknown / other ids -> last)."""
VOTE_INDEX[:NUM_CLASSES] = np.arange(NUM_CLASSES)
VOTE_INDEX.setflags(write=False)
VOTE_LABEL = np.array([*range(NUM_CLASSES), UNKNOWN], dtype=np.uint8)
"""(NUM_VOTES,) uint8: vote slot -> label id (the last slot -> 255)."""
VOTE_LABEL.setflags(write=False)


def color_lut_rgb() -> np.ndarray:
    """A (256, 3) uint8 lookup table: class id -> RGB display colour (grey for unknown ids)."""
    lut = np.full((256, 3), 128, dtype=np.uint8)
    for cid, rgb in CLASS_COLORS_RGB.items():
        lut[cid] = rgb
    return lut
