"""Terrain analysis (CMU terrainAnalysis reimplementation): the test plan of terrain.md §12.

Scenes are dense point sets sampled afresh every frame on the surfaces a LiDAR returns from
(ground z = 0 except under objects, object tops and sides; no occlusion shadows), sensor at
z = 0.75 m, identity attitude, 10 Hz, >= 20 frames, seeded RNG. "Output" = the last frame.
Expected values marked "measured" in terrain.md §12 are asserted with tolerances. At the end,
parity with a model of the node written from the specification (tests/terrain_node_reference.py)
on drives that start at and far from the map origin.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial import cKDTree

from tests.terrain_node_reference import NodeReference, agreement
from trailmap.terrain.analysis import TerrainAnalyzer
from trailmap.terrain.cost import fraction_above_per_cell
from trailmap.terrain.params import TerrainParams
from trailmap.terrain.planar import cell_index, ground_elevation, no_data_edges
from trailmap.terrain.store import _LEAF_MASK, _keys_of, _sort_leaves

SENSOR_Z = 0.75
DT_NS = 100_000_000  # 10 Hz


# ----------------------------------------------------------------------------- scene helpers
def ground(rng, density=150.0, radius=7.0, center=(0.0, 0.0), height=None, holes=(), noise=0.0):
    """Points on the ground within ``radius`` of ``center`` (z = height(x, y) or 0)."""
    n = rng.poisson(density * np.pi * radius**2)
    r = radius * np.sqrt(rng.random(n))
    th = 2 * np.pi * rng.random(n)
    x = center[0] + r * np.cos(th)
    y = center[1] + r * np.sin(th)
    z = np.zeros(n) if height is None else height(x, y)
    if noise:
        z = z + rng.uniform(-noise, noise, n)
    keep = np.ones(n, dtype=bool)
    for x0, y0, x1, y1 in holes:
        keep &= ~((x > x0) & (x < x1) & (y > y0) & (y < y1))
    return np.stack([x, y, z], axis=1)[keep]


def box(rng, lo, hi, density=2000.0, top=True, sides=True):
    """Points on the top and the four sides of the axis-aligned box lo..hi (m)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    size = hi - lo
    parts = []
    if top:
        n = rng.poisson(density * size[0] * size[1])
        parts.append(
            np.stack(
                [rng.uniform(lo[0], hi[0], n), rng.uniform(lo[1], hi[1], n), np.full(n, hi[2])],
                axis=1,
            )
        )
    if sides:
        for ax in (0, 1):
            other = 1 - ax
            for val in (lo[ax], hi[ax]):
                n = rng.poisson(density * size[other] * size[2])
                q = np.empty((n, 3))
                q[:, ax] = val
                q[:, other] = rng.uniform(lo[other], hi[other], n)
                q[:, 2] = rng.uniform(lo[2], hi[2], n)
                parts.append(q)
    return np.concatenate(parts) if parts else np.empty((0, 3))


def pose(x=0.0, y=0.0, z=SENSOR_Z):
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t


def in_box(pts, lo, hi, margin=0.0):
    lo, hi = np.asarray(lo) - margin, np.asarray(hi) + margin
    return np.all((pts >= lo) & (pts <= hi), axis=1)


def run_static(params, scene, frames=20, seed=0, sensor=(0.0, 0.0, SENSOR_Z)):
    """Feed ``frames`` frames of ``scene(rng, frame)`` from a static sensor; last output."""
    rng = np.random.default_rng(seed)
    an = TerrainAnalyzer(params)
    out = None
    for f in range(frames):
        out = an.process(scene(rng, f), pose(*sensor), f * DT_NS)
    return out, an


def cells_of(pts, vehicle, size=0.2, half=25):
    k = cell_index(pts[:, 0] - vehicle[0], size, half)
    ll = cell_index(pts[:, 1] - vehicle[1], size, half)
    return k, ll


LAUNCH = TerrainParams()
NODYN = TerrainParams(clear_dy_obs=False)


# ------------------------------------------------------------------------------ parameters
def test_params_presets_and_overrides():
    assert LAUNCH.preset == "cmu_launch"
    assert (LAUNCH.use_sorting, LAUNCH.consider_drop, LAUNCH.clear_dy_obs) == (False, True, True)
    assert (LAUNCH.min_rel_z, LAUNCH.max_rel_z, LAUNCH.abs_dy_obs_rel_z_thre) == (-2.5, 1.0, 0.2)
    cxx = TerrainParams.model_validate({"preset": "cmu_cxx", "max_rel_z": 0.5})
    assert (cxx.use_sorting, cxx.consider_drop, cxx.clear_dy_obs) == (True, False, False)
    assert (cxx.min_rel_z, cxx.max_rel_z) == (-1.5, 0.5)  # explicit value wins over the preset
    assert TerrainParams.cmu_cxx().max_rel_z == 0.2
    assert TerrainParams.cmu_cxx(use_sorting=False).use_sorting is False
    assert LAUNCH.cost.mode == "linear" and LAUNCH.cost.threshold == 0.1
    assert LAUNCH.crop_radius == 11.0 and LAUNCH.gather_half_width == 5
    with pytest.raises(ValidationError):
        TerrainParams(no_such_parameter=1)
    with pytest.raises(ValidationError):
        TerrainParams(planar_voxel_width=50)
    with pytest.raises(ValidationError):
        TerrainParams(cost={"mode": "quadratic"})
    # Leaf keys hold 2**14 leaves per axis and bucket: absurdly small leaves are refused.
    with pytest.raises(ValidationError, match="scan_voxel_size"):
        TerrainParams(scan_voxel_size=0.001)
    assert TerrainParams(scan_voxel_size=0.004).scan_voxel_size == 0.004


@pytest.mark.parametrize("case", ["compact", "wrap", "full_range"])
def test_sort_leaves_is_a_stable_sort_of_the_leaf_keys(case):
    # The packed np.sort (compact and straddling the modulo wrap) and the argsort fallback
    # (spans too wide to pack) give the stable order of the leaf keys and their groups.
    rng = np.random.default_rng(11)
    n = 20_000 if case != "full_range" else 9_000
    slot = rng.integers(0, 441, n)
    if case == "compact":
        leaf = rng.integers(0, 300, (3, n)) + np.array([[8000], [8100], [8190]])
    elif case == "wrap":  # x and z on both sides of the wrap (indices -150 .. 149)
        leaf = rng.integers(-150, 150, (3, n)) & _LEAF_MASK
        leaf[1] = rng.integers(100, 400, n)
    else:
        leaf = rng.integers(0, _LEAF_MASK + 1, (3, n))
    leaf[:, n // 2 :] = leaf[:, : n - n // 2]  # repeated leaves: groups of several points
    slot[n // 2 :] = slot[: n - n // 2]
    key = _keys_of(slot, leaf)
    order, first = _sort_leaves(slot, leaf, 441)
    expect = np.argsort(key, kind="stable")
    np.testing.assert_array_equal(order, expect)
    sk = key[expect]
    np.testing.assert_array_equal(first, np.r_[True, sk[1:] != sk[:-1]])
    assert first.sum() < n  # there are groups


def test_cell_index_cxx_convention():
    # floor((d + s/2)/s) + h, except one lower when the quotient is exactly a negative integer.
    assert cell_index(np.array([0.0]), 0.2, 25)[0] == 25
    assert cell_index(np.array([-0.09]), 0.2, 25)[0] == 25
    assert cell_index(np.array([0.11]), 0.2, 25)[0] == 26
    assert cell_index(np.array([-0.7]), 0.5, 10)[0] == 9  # quotient -0.9 -> floor -1
    assert cell_index(np.array([-0.75]), 0.5, 10)[0] == 8  # quotient exactly -1 -> one lower
    assert cell_index(np.array([-1.5]), 1.0, 10)[0] == 8
    assert cell_index(np.array([-1.4]), 1.0, 10)[0] == 9
    assert cell_index(np.array([10.49]), 1.0, 10)[0] == 20
    assert cell_index(np.array([10.5]), 1.0, 10)[0] == 21


# ------------------------------------------------------------------------------ §12.1 plane
def test_flat_plane():
    out, an = run_static(LAUNCH, lambda rng, f: ground(rng, 200.0, 10.0))
    assert len(out) > 20000
    assert out.frame_id == "map"
    assert np.all(np.abs(out.height) < 1e-5)
    d = out.points - [0.0, 0.0, SENSOR_Z]
    assert np.all(np.abs(d[:, :2]) < 5.1)
    assert np.all((d[:, 2] > LAUNCH.min_rel_z) & (d[:, 2] < LAUNCH.max_rel_z))
    # Every planar cell with >= minBlockPointNum samples (and not flagged dynamic) is covered.
    g = an.last_grid
    k, ll = cells_of(out.points, g.vehicle)
    covered = np.zeros((51, 51), dtype=bool)
    covered[k, ll] = True
    expected = (g.counts >= 10) & (g.dyn < 1)
    assert np.array_equal(covered, expected)
    assert covered.mean() > 0.98
    # minDyObsDis: stored points within 0.3 m of the sensor always flag their cell.
    assert np.hypot(d[:, 0], d[:, 1]).min() > 0.3


# --------------------------------------------------------------------------- §12.2-3 boxes
SMALL_LO, SMALL_HI = (2.3, -0.2, 0.0), (2.7, 0.2, 0.3)


def small_box_scene(rng, f):
    return np.concatenate(
        [ground(rng, holes=[(2.3, -0.2, 2.7, 0.2)]), box(rng, SMALL_LO, SMALL_HI)]
    )


def test_small_box():
    out, _ = run_static(LAUNCH, small_box_scene)
    p, h = out.points, out.height
    foot = in_box(p, SMALL_LO, (2.7, 0.2, 1.0), margin=1e-9)
    top = foot & (p[:, 2] > 0.2999)
    side = in_box(p, SMALL_LO, SMALL_HI, margin=0.03) & ~top
    far_ground = ~in_box(p, SMALL_LO, SMALL_HI, margin=0.1)
    assert top.sum() > 50 and side.sum() > 50 and far_ground.sum() > 10000
    assert np.all(np.abs(h[top] - 0.30) <= 0.01)
    assert np.all((h[side] >= 0.0) & (h[side] <= 0.3 + 1e-6))
    assert np.all(np.abs(h[far_ground]) < 1e-5)
    # Planner / paper rules (§9, §12.16): the box cells block (> 0.15), plain ground does not.
    frac = fraction_above_per_cell(p, h, 0.15, 0.2, (0.0, 0.0))
    assert frac[(12, 0)] > 0.5 and frac[(13, 0)] > 0.5  # cells of the box (x = 2.4, 2.6)
    box_cells = {(a, b) for a in range(11, 15) for b in range(-2, 3)}
    assert max(f for c, f in frac.items() if c not in box_cells) == 0.0  # plain ground


WIDE_LO, WIDE_HI = (2.0, -1.0, 0.0), (4.0, 1.0, 0.3)


def test_wide_box_rim_vs_interior():
    def scene(rng, f):
        return np.concatenate(
            [ground(rng, holes=[(2.0, -1.0, 4.0, 1.0)]), box(rng, WIDE_LO, WIDE_HI, density=1000.0)]
        )

    out, _ = run_static(LAUNCH, scene)
    p, h = out.points, out.height
    top = in_box(p, (2.0, -1.0, 0.2999), (4.0, 1.0, 0.3001))
    edge_d = np.minimum.reduce([p[:, 0] - 2.0, 4.0 - p[:, 0], p[:, 1] + 1.0, 1.0 - p[:, 1]])
    rim = top & (edge_d < 0.15)
    interior = top & (edge_d >= 0.4)
    assert rim.sum() > 100 and interior.sum() > 300
    assert np.all(np.abs(h[rim] - 0.3) < 0.02)
    assert np.all(h[interior] < 0.01)
    # Cell statistics (§12.16): rim cells block, interior cells read as traversable.
    frac = fraction_above_per_cell(p, h, 0.1, 0.2, (0.0, 0.0))
    assert frac[(15, 0)] == 0.0  # x = 3.0, y = 0: box interior
    assert frac[(10, 0)] > 0.5  # x = 2.0: front rim


# --------------------------------------------------------------------------------- §12.4 slopes
@pytest.mark.parametrize(
    ("deg", "mean", "mx", "f10", "f15"),
    [(10, 0.051, 0.070, 0.0, 0.0), (20, 0.106, 0.145, 0.57, 0.0), (30, 0.166, 0.230, 0.98, 0.66)],
)
def test_slope_along_x(deg, mean, mx, f10, f15):
    g = np.tan(np.radians(deg))
    out, _ = run_static(LAUNCH, lambda rng, f: ground(rng, 200.0, 6.0, height=lambda x, y: g * x))
    p, h = out.points, out.height
    near = np.hypot(p[:, 0], p[:, 1]) <= 3.5
    hn = h[near]
    assert len(hn) > 3000
    assert hn.max() <= 0.4 * g + 0.01
    assert hn.mean() == pytest.approx(mean, abs=0.008)
    assert hn.max() == pytest.approx(mx, abs=0.012)
    assert (hn > 0.1).mean() == pytest.approx(f10, abs=0.08)
    assert (hn > 0.15).mean() == pytest.approx(f15, abs=0.08)


def test_slope_diagonal_20deg():
    g = np.tan(np.radians(20))
    out, _ = run_static(
        LAUNCH,
        lambda rng, f: ground(rng, 200.0, 6.0, height=lambda x, y: g * (x + y) / np.sqrt(2)),
    )
    p, h = out.points, out.height
    hn = h[np.hypot(p[:, 0], p[:, 1]) <= 3.5]
    assert hn.max() <= 0.57 * g + 0.01
    assert hn.mean() == pytest.approx(0.143, abs=0.01)
    assert hn.max() == pytest.approx(0.201, abs=0.015)


# --------------------------------------------------------------------- §12.5-8 pole, overhang
def test_tall_thin_pole():
    lo, hi = (1.95, 0.95, 0.0), (2.05, 1.05, 3.0)

    def scene(rng, f):
        return np.concatenate(
            [ground(rng, holes=[(1.95, 0.95, 2.05, 1.05)]), box(rng, lo, hi, density=4000.0)]
        )

    out, an = run_static(LAUNCH, scene)
    p, h = out.points, out.height
    assert np.all((h >= 0) & (h < 1.5))
    pole = in_box(p, lo, hi, margin=0.01) & (p[:, 2] > 0.1)
    assert pole.sum() > 20
    assert p[pole, 2].max() < 1.5  # h = z - 0 < vehicleHeight; also Δz < maxRelZ (z < 1.75)
    assert p[pole, 2].max() > 1.3
    stored, _ = an.stored_points()
    stored_pole = in_box(stored, lo, hi, margin=0.01)
    assert stored[stored_pole, 2].max() > 1.75  # stored (widened band) but never output


def test_overhang_not_output():
    lo, hi = (2.0, -2.0, 1.6), (3.0, -1.0, 1.6)

    def scene(rng, f):
        return np.concatenate([ground(rng), box(rng, lo, hi, sides=False)])

    out, an = run_static(LAUNCH, scene)
    p, h = out.points, out.height
    assert not np.any(p[:, 2] > 1.0)  # plate: Δz = 0.85 < maxRelZ but h = 1.6 >= 1.5
    under = in_box(p, (2.0, -2.0, -0.1), (3.0, -1.0, 0.1))
    assert under.sum() > 200 and np.all(h[under] < 1e-5)
    stored, _ = an.stored_points()
    assert in_box(stored, lo, hi, margin=0.01).sum() > 100


def test_sparse_cell_needs_min_block_point_num():
    # Ground only near the vehicle; two isolated clusters appear in the last frame only.
    # Points in distinct 5 cm leaves, all inside one 0.2 m planar cell.
    gx, gy = np.meshgrid([-0.075, -0.025, 0.025, 0.075], [-0.025, 0.025, 0.075])
    leaves = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(12)])
    lone = leaves[:6] + np.array([4.0, 0.0, 0.0])  # 6 samples
    dense = leaves + np.array([0.0, 4.0, 0.0])  # 12 samples

    def scene(rng, f):
        g = ground(rng, 150.0, 2.5)
        return np.concatenate([g, lone, dense]) if f == 19 else g

    out, _ = run_static(LAUNCH, scene)
    p = out.points
    assert not np.any(np.hypot(p[:, 0] - 4.0, p[:, 1]) < 0.5)  # 6 samples < 10: no output
    assert np.sum(np.hypot(p[:, 0], p[:, 1] - 4.0) < 0.5) == 12  # 12 samples: output


def test_crop_band():
    # r = 5 m: widened band (-3.5, 2.0) relative to the sensor; fixed band (-2.5, 1.0).
    inside = np.array([[5.0, 0.0, SENSOR_Z + 1.9]])
    outside = np.array([[0.0, 5.0, SENSOR_Z + 2.1]])

    def scene(rng, f):
        return np.concatenate([ground(rng), inside, outside])

    out, an = run_static(NODYN, scene)
    stored, _ = an.stored_points()
    assert np.min(np.linalg.norm(stored - inside, axis=1)) < 1e-9  # stored
    assert np.min(np.linalg.norm(stored - outside, axis=1)) > 1.0  # never stored
    assert np.min(np.linalg.norm(out.points - inside, axis=1)) > 1.0  # never output
    assert len(out) > 10000


# ------------------------------------------------------------------------ §12.9 rough ground
def _rough(params):
    return run_static(params, lambda rng, f: ground(rng, 200.0, 6.0, noise=0.05), seed=3)[0]


def test_rough_ground_min_and_quantile_modes():
    h_min = _rough(LAUNCH).height
    assert h_min.min() >= 0.0
    assert h_min.max() == pytest.approx(0.100, abs=0.012)
    assert h_min.mean() == pytest.approx(0.049, abs=0.006)
    # Quantile ground, considerDrop off: points below the ground estimate are dropped.
    h_q = _rough(LAUNCH.model_copy(update={"use_sorting": True, "consider_drop": False})).height
    assert h_q.min() >= 0.0
    assert len(h_q) / len(h_min) == pytest.approx(0.751, abs=0.03)
    assert h_q.max() == pytest.approx(0.077, abs=0.012)
    # considerDrop on: the same points as min mode, with |z - ground|.
    h_d = _rough(LAUNCH.model_copy(update={"use_sorting": True, "consider_drop": True})).height
    assert len(h_d) == len(h_min)
    assert h_d.mean() == pytest.approx(0.029, abs=0.006)
    assert h_d.mean() < h_min.mean()


def test_limit_ground_lift_unit():
    samples = [0.0] + [0.5] * 9
    q = TerrainParams(use_sorting=True, quantile_z=0.25)
    assert ground_elevation(samples, q) == 0.5  # index int(0.25 * 10) = 2
    lifted = q.model_copy(update={"limit_ground_lift": True})
    assert ground_elevation(samples, lifted) == pytest.approx(0.15)
    assert ground_elevation(samples, LAUNCH) == 0.0  # min mode
    assert ground_elevation([3.0, 1.0, 2.0], q) == 1.0  # n = 3 -> index 0


# ------------------------------------------------------------------------------ §12.10 decay
def _decay_run(center, density, frames=60):
    lo = (center - 0.15, -0.15, 0.0)
    hi = (center + 0.15, 0.15, 0.3)

    def scene(rng, f):
        g = ground(rng, density, 7.0)
        return np.concatenate([g, box(rng, lo, hi)]) if f == 0 else g

    rng = np.random.default_rng(5)
    an = TerrainAnalyzer(NODYN)
    seen = []
    for f in range(frames):
        out = an.process(scene(rng, f), pose(), f * DT_NS)
        seen.append(bool(np.any(in_box(out.points, (lo[0], lo[1], 0.1), hi, margin=0.01))))
    return np.array(seen)


@pytest.mark.parametrize("density", [150.0, 60.0])
def test_decay_beyond_no_decay_dis(density):
    seen = _decay_run(4.5, density)
    assert seen[0]
    last = np.flatnonzero(seen).max() * 0.1  # t of the last frame with output (s)
    assert 2.0 - 0.1 - 1e-9 <= last <= 4.0 - 0.1 + 1e-9  # gone 2..4 s after it was seen
    assert np.all(seen[: int(round(last * 10)) + 1])  # continuously present until then
    if density == 150.0:  # buckets maintained every scan: gone exactly decayTime after
        assert last == pytest.approx(1.9)
    else:  # maintained every other scan: last seen at t = 2.0 s (the measured C++ value)
        assert last == pytest.approx(2.0)


def test_no_decay_within_no_decay_dis():
    assert np.all(_decay_run(3.0, 150.0))


# ------------------------------------------------------------------- §12.11 dynamic obstacles
PERSON_LO, PERSON_HI = (2.8, -0.2, 0.0), (3.2, 0.2, 1.7)


def _person_run(params, frames=26):
    def scene(rng, f):
        if f <= 9:
            return np.concatenate(
                [
                    ground(rng, holes=[(2.8, -0.2, 3.2, 0.2)]),
                    box(rng, PERSON_LO, PERSON_HI, density=1500.0),
                ]
            )
        return ground(rng)

    rng = np.random.default_rng(7)
    an = TerrainAnalyzer(params)
    present = []
    for f in range(frames):
        out = an.process(scene(rng, f), pose(), f * DT_NS)
        person = in_box(out.points, (2.8, -0.2, 0.2), PERSON_HI, margin=0.01)
        present.append(int(person.sum()))
    return np.array(present)


def test_dynamic_obstacle_cleared():
    present = _person_run(LAUNCH)
    assert np.all(present[:10] > 50)
    assert np.all(present[11:] == 0)


def test_dynamic_obstacle_kept_without_clear_dy_obs():
    present = _person_run(NODYN)
    assert np.all(present > 50)  # within noDecayDis: never decays


@pytest.mark.parametrize(("thre", "cleared"), [(0.2, True), (0.0, False)])
def test_abs_dy_obs_rel_z_thre(thre, cleared):
    # A low object 0.6 m away whose top is seen at -17.6 deg (outside the +-16 deg VFOV) but
    # only 0.19 m below the sensor: only the 2023+ |z| < absDyObsRelZThre test flags it.
    lo, hi = (0.42, -0.08, 0.0), (0.58, 0.08, SENSOR_Z - 0.19)  # r < 0.19 / tan(16 deg)
    params = LAUNCH.model_copy(update={"abs_dy_obs_rel_z_thre": thre})

    def scene(rng, f):
        g = ground(rng, 150.0, 4.0)
        return np.concatenate([g, box(rng, lo, hi, density=8000.0, sides=False)]) if f < 5 else g

    rng = np.random.default_rng(11)
    an = TerrainAnalyzer(params)
    for f in range(10):
        out = an.process(scene(rng, f), pose(), f * DT_NS)
        top = in_box(out.points, (lo[0], lo[1], hi[2] - 0.03), hi, margin=0.01)
        if f < 5:
            assert top.sum() >= 10
    assert (top.sum() == 0) == cleared


# --------------------------------------------------------------------- §12.12 roll-over drive
def test_drive_and_return_roll_over():
    rng = np.random.default_rng(9)
    an = TerrainAnalyzer(LAUNCH)
    xs = np.concatenate([np.arange(0, 301), np.arange(299, -1, -1)]) * 0.1  # 1 m/s, 10 Hz
    out = None
    for f, x in enumerate(xs):
        out = an.process(ground(rng, 20.0, 6.0, center=(x, 0.0)), pose(x), f * DT_NS)
        d = out.points[:, :2] - (x, 0.0)
        assert np.all(np.abs(d) < 5.1)
        if f % 5 == 0:
            stored, _ = an.stored_points()
            assert np.all(np.abs(stored[:, :2] - (x, 0.0)) < 12.5)
        if f == 300:  # turnaround at x = 30: everything from the start has been dropped
            assert stored[:, 0].min() > 30.0 - 12.5
            assert an.grid_shift[0] >= 29
    assert an.grid_shift[0] in (0, 1) and an.grid_shift[1] == 0
    assert len(out) > 3000
    assert np.all(np.abs(out.height) < 1e-5)  # re-visited ground


# ------------------------------------------------------------- §12.13 translation invariance
@functools.lru_cache(maxsize=8)
def _moving_scene_outputs(offset, params=LAUNCH, frames=30):
    rng = np.random.default_rng(13)
    off = np.asarray(offset, dtype=np.float64)
    an = TerrainAnalyzer(params)
    out = None
    for f in range(frames):
        x = 0.1 * f
        pts = np.concatenate(
            [
                ground(rng, 150.0, 7.0, center=(x, 0.0), height=lambda u, v: 0.05 * u + 0.03 * v),
                box(rng, (3.31, -0.62, 0.0), (3.92, 0.23, 0.37)),
            ]
        )
        out = an.process(pts + off, pose(x, 0.0, SENSOR_Z + 0.05 * x) + _tr(off), f * DT_NS)
    return out


def _tr(off):
    t = np.zeros((4, 4))
    t[:3, 3] = off
    return t


BASE_OFFSET = (2.0, 3.0, 0.0)


@pytest.mark.parametrize("offset", [(7.0, 5.0, 10.0), (500000.0, 4400000.0, 300.0)])
def test_translation_invariance(offset):
    # Whole-metre translations between starts on the same side of the map origin, more than
    # 1 m from it per axis: the bucket array starts at the map origin and rolls to the first
    # pose (as the node's), so it then sits at the same place relative to the drive.
    # (Surfaces lying exactly on a 5 cm leaf boundary would flip leaves on rounding noise;
    # the box faces are placed off the boundaries, as real surfaces are.)
    base = _moving_scene_outputs(BASE_OFFSET)
    moved = _moving_scene_outputs(tuple(np.add(BASE_OFFSET, offset)))
    assert len(base) > 5000
    assert abs(len(moved) - len(base)) <= 0.005 * len(base)
    dist, idx = cKDTree(moved.points - np.asarray(offset)).query(base.points)
    ok = (dist < 1e-3) & (np.abs(moved.height[idx] - base.height) < 1e-3)
    assert ok.mean() >= 0.995
    assert np.max(base.height) > 0.3  # the box is part of the comparison


def test_cmu_compat_sentinel_and_float32():
    base = _moving_scene_outputs((0.0, 0.0, 0.0))
    compat = _moving_scene_outputs((0.0, 0.0, 0.0), TerrainParams(cmu_compat=True))
    dist, _ = cKDTree(compat.points).query(base.points)
    assert (dist < 1e-3).mean() > 0.95
    # Absolute z >= 1000 m breaks the C++ min-ground search: nothing is output.
    high = (0.0, 0.0, 1200.0)
    assert len(_moving_scene_outputs(high, TerrainParams(cmu_compat=True))) == 0
    assert abs(len(_moving_scene_outputs(high)) - len(base)) <= 0.005 * len(base)


def _first_ns_rounding(sign: int, start_ns: int = 2_000_000_001) -> int:
    """First stamp (ns, >= start) whose time in s rounds to float32 by more than 50 ns in the
    direction ``sign`` (+1: float32 above the float64 time, -1: below)."""
    ns = start_ns
    while sign * (float(np.float32(ns * 1e-9)) - ns * 1e-9) <= 5e-8:
        ns += 1
    return ns


@pytest.mark.parametrize("sign", [1, -1])
def test_maintenance_timer_is_float32(sign):
    # A sparse bucket (3 points a scan, never count-triggered) is maintained by its timer
    # alone: t - last >= voxel_time_update_thre. The node keeps the last maintenance time
    # (terrainVoxelUpdateTime) as float, so the timer is rounded to float32 (in both modes)
    # and the bucket is maintained a scan earlier or later than with a float64 timer.
    thr = LAUNCH.voxel_time_update_thre
    ns_a = _first_ns_rounding(sign)  # first maintenance (t_a >= thr since the start)
    t_a = ns_a * 1e-9
    ns_b = ns_a + int(thr * 1e9) + sign * 20  # 20 ns after (before) t_a + thr
    t_b = ns_b * 1e-9
    rule64 = t_b - t_a >= thr
    rule32 = t_b - float(np.float32(t_a)) >= thr
    assert rule64 != rule32  # the two rules disagree at t_b (else the test shows nothing)
    stamps = [0, 500_000_000, 1_000_000_000, 1_500_000_000, ns_a,
              ns_a + 500_000_000, ns_a + 1_000_000_000, ns_a + 1_500_000_000, ns_b,
              ns_b + 100_000_000]  # fmt: skip
    pts = np.array([[2.325, 1.325, 0.0], [2.425, 1.325, 0.0], [2.325, 1.425, 0.0]])  # 3 leaves
    rule = rule32
    for compat in (False, True):
        an = TerrainAnalyzer(LAUNCH.model_copy(update={"cmu_compat": compat}))
        stored = []
        for ns in stamps:
            an.process(pts, pose(), ns)
            stored.append(len(an.stored_points()[1]))
        # Maintenance merges the bucket's raw points into its 3 leaves.
        assert stored[:4] == [3, 6, 9, 12] and stored[4] == 3
        assert stored[5:8] == [6, 9, 12]
        assert stored[8] == (3 if rule else 15)
        assert stored[9] == (6 if rule else 3)  # maintained at t_b or at the scan after


def test_no_data_obstacles():
    params = LAUNCH.model_copy(update={"no_data_obstacle": True})
    rng = np.random.default_rng(17)
    an = TerrainAnalyzer(params)
    hole = (6.0, 1.0, 7.0, 2.0)
    for f in range(52):
        x = 0.1 * f
        out = an.process(ground(rng, 120.0, 7.5, center=(x, 0.0), holes=[hole]), pose(x), f * DT_NS)
        nd = np.isclose(out.height, 1.5) & np.isclose(out.points[:, 2], SENSOR_Z)
        if x < 3.95:
            assert nd.sum() == 0
        if x > 4.05:
            g = an.last_grid
            unsupported = g.counts < 10
            assert nd.sum() == 4 * unsupported.sum() > 0
            q = out.points[nd]
            centres = (q.reshape(-1, 4, 3).mean(axis=1))[:, :2]
            k, ll = cells_of(np.column_stack([centres, np.zeros(len(centres))]), g.vehicle)
            assert np.all(unsupported[k, ll])
            off = np.abs(q[:, :2] - np.repeat(centres, 4, axis=0))
            assert np.allclose(off, 0.05)
            # The hole lies in the grid once x > 4: its inner cells are obstacles.
            assert np.any(
                in_box(
                    np.column_stack([centres, np.zeros(len(centres))]),
                    (6.2, 1.2, -1),
                    (6.8, 1.8, 1),
                )
            )


def test_no_data_erosion_unit():
    unsupported = np.zeros((9, 9), dtype=bool)
    unsupported[2:7, 2:7] = True
    assert (no_data_edges(unsupported, 0) > 0).sum() == 25
    edge = no_data_edges(unsupported, 1)
    emitting = edge > 1
    assert emitting.sum() == 9 and emitting[3:6, 3:6].all()


# ---------------------------------------------------------------------------- §12.15 clearing
def test_clearing_request():
    rng = np.random.default_rng(19)
    an = TerrainAnalyzer(LAUNCH)
    for f in range(15):
        pts = np.concatenate([ground(rng), box(rng, (2.0, 2.0, 0.0), (2.4, 2.4, 0.3))])
        out = an.process(pts, pose(), f * DT_NS, clearing_radius=3.5 if f == 10 else None)
        r = np.hypot(out.points[:, 0], out.points[:, 1])
        stored, _ = an.stored_points()
        if f == 10:
            assert r.min() >= 3.5
            assert np.hypot(stored[:, 0], stored[:, 1]).min() >= 3.5
            assert len(out) > 1000  # points beyond the radius remain
        elif f == 11:
            assert r.min() < 1.5  # the next scan refills the map
    assert np.any(out.height > 0.25)


# --------------------------------------------------------------------------- robustness extras
def test_empty_nan_scans_and_pose_forms():
    rng = np.random.default_rng(23)
    an = TerrainAnalyzer(LAUNCH)
    assert len(an.process(np.empty((0, 3)), pose(), 0)) == 0  # first scan empty
    for f in range(1, 6):
        pts = ground(rng, 150.0, 6.0)
        pts[::50] = np.nan  # non-finite rows are dropped
        pts[1::97, 2] = np.inf
        out = an.process(pts, (0.0, 0.0, SENSOR_Z, 0.0, 0.0, 0.0), f * DT_NS)  # xyz + rpy
        assert np.all(np.isfinite(out.points)) and np.all(np.isfinite(out.height))
    n_before = len(out)
    out = an.process(np.full((100, 3), np.nan), pose(), 6 * DT_NS)  # all-NaN scan
    assert len(out) > 0.8 * n_before  # the stored map is still output
    assert np.all(np.abs(out.height) < 1e-5)
    with pytest.raises(ValueError):
        an.process(np.zeros((1, 3)), np.eye(3), 7 * DT_NS)


def test_time_reversal_and_pose_jump_reset_state():
    rng = np.random.default_rng(29)
    an = TerrainAnalyzer(LAUNCH)
    for f in range(5):
        an.process(ground(rng), pose(), f * DT_NS)
    assert not an.last_reset and len(an.stored_points()[1]) > 0
    an.process(ground(rng), pose(), 2 * DT_NS)  # stamp went backwards
    assert an.last_reset and "backwards" in an.last_reset_reason
    an.process(ground(rng, center=(50.0, 0.0)), pose(50.0), 3 * DT_NS)  # 50 m jump
    assert an.last_reset and "jump" in an.last_reset_reason and an.n_resets == 2
    stored, t_obs = an.stored_points()
    assert np.all(np.abs(stored[:, 0] - 50.0) < 12.0) and np.all(t_obs == 0.0)
    assert np.allclose(an.origin, [50.0, 0.0, 1.0])


# ------------------------------------------------------------ parity with a model of the node
def test_matches_node_reference():
    # A sparse moving scene (buckets both count- and time-maintained, grid roll-over, a
    # disappearing obstacle for the dynamic-obstacle passes) through both implementations.
    rng = np.random.default_rng(31)
    an = TerrainAnalyzer(LAUNCH)
    ref = NodeReference(LAUNCH)
    tallest = []
    for f in range(24):  # t = 0 .. 2.3 s: count-, then time-triggered maintenance
        x, y = 0.07 * f, -0.05 * f  # rolls the grid in +x and -y
        pts = ground(rng, 8.0, 7.5, center=(x, y), height=lambda u, w: 0.1 * np.sin(u) + 0.04 * w)
        if f < 12:
            pts = np.concatenate([pts, box(rng, (2.1, 0.3, 0.0), (2.5, 0.8, 0.9), density=100.0)])
        vp = (x, y, SENSOR_Z + 0.1 * np.sin(x) + 0.04 * y)
        out = an.process(pts, pose(*vp), f * DT_NS)
        expect = ref.process(pts, pose(*vp), f * DT_NS)
        assert len(out) == len(expect)
        if len(expect):
            dist, idx = cKDTree(out.points).query(expect[:, :3])
            assert dist.max() < 1e-9
            assert np.allclose(out.height[idx], expect[:, 3], atol=1e-9)
        tallest.append(out.height.max(initial=0.0))
    assert len(out) > 300 and an.grid_shift == (1, -1)
    assert min(tallest[3:12]) > 0.5 and max(tallest[14:]) < 0.5  # box seen, then cleared


# Rock faces off the 5 cm leaf lattice (a face exactly on a leaf border splits on rounding).
ROCKS = [
    ((2.31, -1.12, -0.1), (2.87, -0.41, 0.35)),
    ((5.22, 1.43, -0.1), (5.88, 2.61, 0.6)),
    ((8.71, -3.62, -0.1), (9.53, -2.19, 0.45)),
    ((12.42, 3.11, -0.1), (13.04, 4.38, 0.3)),
]


def _relief(u, w):
    return 0.3 * np.sin(0.4 * u) * np.cos(0.3 * w) + 0.05 * np.sin(2.1 * u + 1.3 * w)


def _drive_scans(start, heading_deg, step, frames, seed=41):
    """Scans of a drive from ``start`` (x, y) along ``heading_deg``, ``step`` m per scan at
    10 Hz over relief ground and rocks (placed relative to the start), sensor 0.75 m up."""
    rng = np.random.default_rng(seed)
    c, s = math.cos(math.radians(heading_deg)), math.sin(math.radians(heading_deg))
    o = np.array([start[0], start[1], 0.0])
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    for f in range(frames):
        u = step * f  # distance along the drive
        pts = [ground(rng, 60.0, 9.0, center=(u, 0.0), height=_relief)]
        for lo, hi in ROCKS:
            if abs(lo[0] - u) < 12.0 or abs(hi[0] - u) < 12.0:
                q = box(rng, lo, hi, density=400.0)
                q[:, 2] += _relief(q[:, 0], q[:, 1])
                pts.append(q)
        world = np.concatenate(pts) @ rot.T + o
        p = pose(*(rot @ (u, 0.0, float(_relief(u, 0.0)) + SENSOR_Z) + o))
        p[:3, :3] = rot
        yield world, p, f * DT_NS


@pytest.mark.parametrize("step", [0.1, 0.5, 1.0])
@pytest.mark.parametrize(
    ("start", "heading_deg"),
    [((0.0, 0.0), 0.0), ((60.7, -40.6), 0.0), ((-1000.7, 1000.6), 180.0), ((25.6, 14.7), 63.0)],
)
def test_default_mode_agrees_with_the_node_on_moving_drives(start, heading_deg, step):
    # The default mode against the node model, from the origin and from starts 60 m and
    # 1.4 km away (the bucket array starts at the map origin and rolls to the first pose, as
    # the node's): >= 99 % of the points agree on every frame.
    an = TerrainAnalyzer(LAUNCH)
    ref = NodeReference(LAUNCH)
    shares, sizes = [], []
    for pts, p, ns in _drive_scans(start, heading_deg, step, 30):
        out = an.process(pts, p, ns)
        expect = ref.process(pts, p, ns)
        shares.append(agreement(out.points, out.height, expect[:, :3], expect[:, 3]))
        sizes.append(len(expect))
    assert min(sizes) > 3000 and not an.n_resets
    assert min(shares) >= 0.99, f"worst frame {min(shares):.4f} (frame {np.argmin(shares)})"
