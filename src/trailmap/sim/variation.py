"""Generated parks: a new world config drawn from a world seed within a
:class:`~trailmap.sim.config.WorldVariation`'s ranges."""

from __future__ import annotations

import itertools

import numpy as np

from trailmap.sim.config import WorldConfig, WorldVariation
from trailmap.sim.trails import catmull_rom


def _uniform(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(*lo_hi))


def _count(rng: np.random.Generator, lo_hi: tuple[int, int]) -> int:
    return int(rng.integers(lo_hi[0], lo_hi[1] + 1))


def generate_world(
    base: WorldConfig, world_seed: int, variation: WorldVariation | None = None
) -> WorldConfig:
    """A new park drawn from ``world_seed`` (>= 0) within the ranges of ``variation``.

    It keeps ``base``'s trail network and routes (same trail names, each trail still starting
    where the trail before it on a route ends, so every route of ``base`` exists), bounds and
    resolutions, and draws everything else: a quarter-turn / mirror of the whole park, moved
    interior control points and extra bends, trail widths, rough stretches, hazards and
    structures along the trails, hill heights and the number of seeded hills, object densities,
    the world seed of the procedural details (placement of trees, bushes, rocks and roots,
    terrain noise, textures) and the camera's appearance (sun azimuth uniform on the circle).
    Deterministic: the same ``base``, seed and ranges give the same config.
    """
    v = variation or WorldVariation()
    rng = np.random.default_rng(np.random.SeedSequence(world_seed))
    xmin, xmax, ymin, ymax = base.bounds
    centre = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2])
    square = np.isclose(xmax - xmin, ymax - ymin)
    quarter = int(rng.integers(4)) if square else 2 * int(rng.integers(2))
    mirror = bool(rng.integers(2))
    if not v.symmetry:
        quarter, mirror = 0, False
    c, s = np.round(np.cos(quarter * np.pi / 2)), np.round(np.sin(quarter * np.pi / 2))
    rot = np.array([[c, -s], [s, c]])
    margin = 3.0
    lo_xy = np.array([xmin + margin, ymin + margin])
    hi_xy = np.array([xmax - margin, ymax - margin])

    def place(p) -> np.ndarray:
        q = np.asarray(p, dtype=float) - centre
        if mirror:
            q = q * [1.0, -1.0]
        return q @ rot.T + centre

    # trail ends and shared points (junctions) only turn with the park: routes stay connected
    ends = [tuple(t.points[i]) for t in base.trails for i in (0, -1)]
    fixed = {p for p in ends} | {
        p for t in base.trails for p in t.points if sum(p in u.points for u in base.trails) > 1
    }
    trails, lengths = [], {}
    for tc in base.trails:
        pts = []
        for p in tc.points:
            q = place(p)
            if tuple(p) not in fixed:
                q = np.clip(q + rng.uniform(-v.point_jitter, v.point_jitter, 2), lo_xy, hi_xy)
            pts.append(q)
        bent = [pts[0]]
        for a, b in itertools.pairwise(pts):
            seg = b - a
            n = float(np.linalg.norm(seg))
            if rng.random() < 0.5 and n > 6.0:
                normal = np.array([-seg[1], seg[0]]) / n
                mid = (a + b) / 2 + normal * rng.uniform(-v.bend_offset, v.bend_offset)
                bent.append(np.clip(mid, lo_xy, hi_xy))
            bent.append(b)
        points = np.round(np.array(bent), 3)
        length = catmull_rom(points).length
        lengths[tc.name] = length
        low = _uniform(rng, v.width_low)
        rough = []
        for _ in range(_count(rng, v.rough_stretches)):
            span = min(_uniform(rng, v.rough_length), max(length - 10.0, 0.0))
            if span <= 0:
                continue
            a = float(rng.uniform(5.0, length - 5.0 - span))
            rough.append((round(a, 2), round(a + span, 2)))
        trails.append(
            dict(
                name=tc.name,
                points=[tuple(map(float, p)) for p in points],
                width=(round(low, 3), round(low + _uniform(rng, v.width_span), 3)),
                rough=sorted(rough),
            )
        )

    names = [t["name"] for t in trails]
    weights = np.array([lengths[n] for n in names]) / sum(lengths.values())
    taken: list[tuple[str, float]] = []  # (trail, s) of hazards and structures

    def spot(edge: float, gap: float) -> tuple[str, float] | None:
        for _ in range(50):
            name = names[int(rng.choice(len(names), p=weights))]
            if lengths[name] <= 2 * edge:
                continue
            at = float(rng.uniform(edge, lengths[name] - edge))
            if all(t != name or abs(at - u) >= gap for t, u in taken):
                taken.append((name, at))
                return name, round(at, 2)
        return None

    hazards = []
    for _ in range(_count(rng, v.hazards)):
        where = spot(10.0, 15.0)
        kind = "rock" if rng.random() < 0.5 else "log"
        size = _uniform(rng, v.hazard_rock_size if kind == "rock" else v.hazard_log_size)
        if where:
            hazards.append(dict(trail=where[0], s=where[1], kind=kind, size=round(size, 3)))
    structures = []
    for _ in range(_count(rng, v.structures)):
        where = spot(3.0, 6.0)
        kind = "bench" if rng.random() < 0.5 else "sign"
        side = 1.0 if rng.random() < 0.5 else -1.0
        offset = side * _uniform(rng, v.structure_offset)
        if where:
            structures.append(dict(trail=where[0], s=where[1], kind=kind, offset=round(offset, 3)))

    t = base.terrain
    hills = []
    for h in t.hills:
        x, y = place((h.x, h.y))
        hills.append(
            dict(x=float(x), y=float(y), height=round(h.height * _uniform(rng, v.hill_scale), 3),
                 sigma=h.sigma)
        )
    clearings = []
    for cl in base.clearings:
        x, y = place((cl.x, cl.y))
        clearings.append(dict(x=float(x), y=float(y), radius=cl.radius))
    d = base.density
    density = dict(
        trees_per_100m2=round(d.trees_per_100m2 * _uniform(rng, v.density_scale), 3),
        bushes_per_100m2=round(d.bushes_per_100m2 * _uniform(rng, v.density_scale), 3),
        rocks_per_100m2=round(d.rocks_per_100m2 * _uniform(rng, v.density_scale), 3),
        roots_per_10m=round(d.roots_per_10m * _uniform(rng, v.density_scale), 3),
        leaning_tree_fraction=round(_uniform(rng, v.leaning_tree_fraction), 3),
    )
    appearance = dict(
        sun_azimuth=round(float(rng.uniform(-np.pi, np.pi)), 4),
        sun_elevation=round(_uniform(rng, v.sun_elevation), 4),
        ambient=round(_uniform(rng, v.ambient), 4),
        diffuse=round(_uniform(rng, v.diffuse), 4),
        haze_distance=round(_uniform(rng, v.haze_distance), 2),
        texture_scale=round(_uniform(rng, v.texture_scale), 4),
        texture_contrast=round(_uniform(rng, v.texture_contrast), 4),
        tint=[
            tuple(float(g) for g in row)
            for row in np.round(1.0 + rng.uniform(-v.tint, v.tint, (8, 3)), 4)
        ],
    )
    return WorldConfig.model_validate(
        dict(
            name=f"{base.name}_w{world_seed}",
            seed=int(rng.integers(2**31)),
            bounds=base.bounds,
            terrain={
                **t.model_dump(),
                "hills": hills,
                "random_hills": _count(rng, v.random_hills),
            },
            trails=trails,
            routes=base.routes,
            hazards=hazards,
            structures=structures,
            clearings=clearings,
            density=density,
            raster_resolution=base.raster_resolution,
            appearance=appearance,
        )
    )
