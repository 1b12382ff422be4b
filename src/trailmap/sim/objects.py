"""The world's objects: hazards on the trails, structures beside them, roots across them and
trees, bushes and rocks around them, each as a triangle mesh (per class) and a ground-truth
record (world frame, metres)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trailmap.classes import TrailClass
from trailmap.sim.config import HazardConfig, WorldConfig
from trailmap.sim.heightfield import HeightField
from trailmap.sim.meshes import box, cylinder, ellipsoid, merge
from trailmap.sim.trails import Trail, TrailIndex

# Which object kinds can a wheeled robot drive over.
TRAVERSABLE_KINDS = frozenset({"root"})


@dataclass(frozen=True)
class WorldObject:
    """One object of the ground truth (position of its base on the ground, world frame)."""

    kind: str  # tree, bush, rock, hazard_rock, log, root, bench, sign
    class_id: int
    x: float
    y: float
    z: float
    height: float  # top above the local ground, m
    radius: float  # horizontal extent (bounding radius), m
    traversable: bool
    trail: str | None = None
    s: float | None = None
    axis: tuple[float, float, float] | None = None  # unit axis of cylinders (trunks, roots)

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items()}


def _hazard_pose(trail: Trail, h: HazardConfig) -> tuple[np.ndarray, float]:
    p = trail.line.at(h.s)
    return p, float(trail.line.heading(h.s))


def place_objects(
    cfg: WorldConfig,
    hf: HeightField,
    trails: dict[str, Trail],
    index: TrailIndex,
    rng: np.random.Generator,
):
    """The world's objects and their meshes merged per class id: hazards, structures, roots,
    then trees, bushes and rocks off the trails and out of the clearings."""
    objects: list[WorldObject] = []
    parts: dict[int, list] = {int(c): [] for c in TrailClass if c != TrailClass.UNKNOWN}
    clear = [(c.x, c.y, c.radius) for c in cfg.clearings]

    def ground(x, y) -> float:
        return float(hf.height_at(x, y))

    # hazards on trails: impassable rocks and fallen trunks
    for h in cfg.hazards:
        trail = trails[h.trail]
        (x, y), heading = _hazard_pose(trail, h)
        g = ground(x, y)
        if h.kind == "rock":
            r = h.size * 0.75
            parts[TrailClass.ROCK].append(
                ellipsoid((x, y, g + h.size * 0.35), (r, r * 0.85, h.size * 0.65), rng, 0.12)
            )
            objects.append(
                WorldObject("hazard_rock", TrailClass.ROCK, x, y, g, h.size, r, False, h.trail, h.s)
            )
            clear.append((x, y, 3.5))
        else:
            length = 5.0
            radius = h.size / 2
            ang = heading + np.pi / 2 + rng.uniform(-0.25, 0.25)
            d = np.array([np.cos(ang), np.sin(ang)]) * length / 2
            z0 = ground(x - d[0], y - d[1]) + radius * 0.85
            z1 = ground(x + d[0], y + d[1]) + radius * 0.85
            parts[TrailClass.TREE_TRUNK].append(
                cylinder((x - d[0], y - d[1], z0), (x + d[0], y + d[1], z1), radius, 14)
            )
            objects.append(
                WorldObject(
                    "log",
                    TrailClass.TREE_TRUNK,
                    x,
                    y,
                    g,
                    radius * 1.85,
                    length / 2,
                    False,
                    h.trail,
                    h.s,
                )
            )
            clear.append((x, y, length / 2 + 3.0))

    # structures beside trails
    for sc in cfg.structures:
        trail = trails[sc.trail]
        p = trail.line.at(sc.s)
        heading = float(trail.line.heading(sc.s))
        n = np.array([-np.sin(heading), np.cos(heading)])
        x, y = p + n * sc.offset
        g = ground(x, y)
        if sc.kind == "bench":
            seat = box((x, y, g + 0.45), (1.6, 0.45, 0.06), heading)
            back = box((x - n[0] * 0.22, y - n[1] * 0.22, g + 0.75), (1.6, 0.05, 0.35), heading)
            legs = []
            for a in (-0.7, 0.7):
                for b in (-0.18, 0.18):
                    lx = x + np.cos(heading) * a - np.sin(heading) * b
                    ly = y + np.sin(heading) * a + np.cos(heading) * b
                    legs.append(box((lx, ly, g + 0.21), (0.08, 0.08, 0.5), heading))
            parts[TrailClass.STRUCTURE].append(merge([seat, back, *legs]))
            objects.append(
                WorldObject(
                    "bench", TrailClass.STRUCTURE, x, y, g, 0.93, 0.85, False, sc.trail, sc.s
                )
            )
        else:
            post = box((x, y, g + 0.9), (0.1, 0.1, 1.8), heading)
            board = box((x, y, g + 1.6), (0.7, 0.05, 0.45), heading)
            parts[TrailClass.STRUCTURE].append(merge([post, board]))
            objects.append(
                WorldObject(
                    "sign", TrailClass.STRUCTURE, x, y, g, 1.83, 0.36, False, sc.trail, sc.s
                )
            )
        clear.append((x, y, 1.5))

    # roots crossing trails (traversable bumps)
    for trail in trails.values():
        count = rng.poisson(cfg.density.roots_per_10m * trail.line.length / 10)
        for s in np.sort(rng.uniform(3.0, trail.line.length - 1.0, count)):
            p = trail.line.at(s)
            w = float(np.interp(s, trail.line.s, trail.width))
            ang = float(trail.line.heading(s)) + np.pi / 2 + rng.uniform(-0.5, 0.5)
            d = np.array([np.cos(ang), np.sin(ang)]) * (w / 2 + 0.35)
            r = rng.uniform(0.035, 0.06)
            a, b = p - d, p + d
            parts[TrailClass.ROOT].append(
                cylinder((*a, ground(*a) - r * 0.3), (*b, ground(*b) - r * 0.3), r, 8)
            )
            objects.append(
                WorldObject(
                    "root",
                    TrailClass.ROOT,
                    float(p[0]),
                    float(p[1]),
                    ground(*p),
                    r * 0.7,
                    w / 2 + 0.35,
                    True,
                    trail.name,
                    float(s),
                )
            )

    # surroundings: trees, bushes, rocks, off the trails and out of clearings
    xmin, xmax, ymin, ymax = cfg.bounds
    area = (xmax - xmin) * (ymax - ymin)
    placed = np.zeros((0, 3))  # x, y, radius

    def candidates(density: float, keepout: float, spacing: float):
        nonlocal placed
        n = rng.poisson(density * area / 100)
        xy = rng.uniform([xmin + 1, ymin + 1], [xmax - 1, ymax - 1], (n * 2, 2))
        d, _, _ = index.query(xy)
        ok = d > keepout
        for cx, cy, cr in clear:
            ok &= np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) > cr
        out = []
        for x, y in xy[ok]:
            if len(out) >= n:
                break
            if len(placed) and np.any(
                np.hypot(placed[:, 0] - x, placed[:, 1] - y) < placed[:, 2] + spacing
            ):
                continue
            out.append((x, y))
            placed = np.vstack([placed, [x, y, spacing]])
        return out

    dens = cfg.density
    for x, y in candidates(dens.trees_per_100m2, 2.4, 1.2):
        r = rng.uniform(0.12, 0.38)
        height = rng.uniform(6.0, 14.0)
        g = ground(x, y)
        lean = np.radians(rng.uniform(5, 14)) if rng.random() < dens.leaning_tree_fraction else 0.0
        az = rng.uniform(0, 2 * np.pi)
        top = np.array(
            [
                x + np.sin(lean) * np.cos(az) * height,
                y + np.sin(lean) * np.sin(az) * height,
                g + np.cos(lean) * height,
            ]
        )
        parts[TrailClass.TREE_TRUNK].append(cylinder((x, y, g - 0.3), top, r, 12))
        axis = (top - [x, y, g]) / np.linalg.norm(top - [x, y, g])
        objects.append(
            WorldObject(
                "tree",
                TrailClass.TREE_TRUNK,
                x,
                y,
                g,
                float(top[2] - g),
                r,
                False,
                axis=tuple(float(v) for v in axis),
            )
        )
    for x, y in candidates(dens.bushes_per_100m2, 1.6, 0.8):
        h = rng.uniform(0.4, 1.5)
        rx, ry = rng.uniform(0.35, 0.9, 2)
        g = ground(x, y)
        parts[TrailClass.VEGETATION].append(
            ellipsoid((x, y, g + h * 0.45), (rx, ry, h * 0.55), rng, 0.18, 1)
        )
        objects.append(WorldObject("bush", TrailClass.VEGETATION, x, y, g, h, max(rx, ry), False))
    for x, y in candidates(dens.rocks_per_100m2, 1.8, 0.8):
        h = rng.uniform(0.2, 0.8)
        r = h * rng.uniform(0.8, 1.4)
        g = ground(x, y)
        parts[TrailClass.ROCK].append(
            ellipsoid((x, y, g + h * 0.3), (r, r * 0.8, h * 0.7), rng, 0.15)
        )
        objects.append(WorldObject("rock", TrailClass.ROCK, x, y, g, h, r, False))
    meshes = {cid: merge(p) for cid, p in parts.items() if p}
    return objects, meshes

