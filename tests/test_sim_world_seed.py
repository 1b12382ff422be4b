"""Parks generated from a world seed (simulate --world-seed); the standard world unchanged."""

from __future__ import annotations

import hashlib
import itertools
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from trailmap.classes import TrailClass
from trailmap.cli import app
from trailmap.robot import load_profile
from trailmap.sim.config import AppearanceConfig, SimConfig, WorldConfig, WorldVariation, load_world
from trailmap.sim.record import simulate
from trailmap.sim.sensors import ZedCamera
from trailmap.sim.trails import catmull_rom
from trailmap.sim.variation import generate_world
from trailmap.sim.world import build_world

from .conftest import REPO, TINY_WORLD

DEFAULT_WORLD = REPO / "configs" / "worlds" / "trail_park.yaml"

# The standard world and a short dataset-only drive through it as the code before world seeds
# existed made them (commit dac54b0): the samples and every test rest on them. The world's
# fingerprint (tests/data/standard_world.json) holds its integer arrays' digests and, per float
# array, its sum and three fixed random projections, compared to a relative 1e-9: numpy's
# AVX-512 kernels round some float functions in the last bit otherwise than its AVX2 ones (the
# heightfield differs by 2e-15 m between such CPUs), so the bytes of the floats are not the
# same on every machine. For the same reason a rendered frame can differ by a level or two in
# a few hundred pixels (numpy limited to its baseline x86-64-v2 kernels: 209 values, one
# frame): the drive's fingerprint (tests/data/standard_frames.json) holds every file's digest
# but the JPEG frames', which are compared as 40x40-pixel block means to 0.05 levels (such a
# CPU moves them by 0.003; consecutive frames differ by up to 20).
STANDARD_WORLD = Path(__file__).parent / "data" / "standard_world.json"
STANDARD_FRAMES = Path(__file__).parent / "data" / "standard_frames.json"
FRAME_BLOCK = 40  # pixels


def world_digest(w) -> str:
    """Exact digest of a world (the same process, the same CPU: determinism)."""
    h = hashlib.sha256()
    r = w.raster
    for a in (w.heightfield.z, w.textures, r.ground_class, r.top_class, r.height, r.trail_sdf,
              r.rough):
        h.update(np.ascontiguousarray(a).tobytes())
    for k in sorted(w.meshes):
        for a in w.meshes[k]:
            h.update(np.ascontiguousarray(a).tobytes())
    for _, route in sorted(w.routes.items()):
        h.update(route.xy.tobytes())
    h.update(json.dumps([o.as_dict() for o in w.objects]).encode())
    return h.hexdigest()


def _array_print(a: np.ndarray):
    a = np.ascontiguousarray(a)
    if not np.issubdtype(a.dtype, np.floating):
        return hashlib.sha256(a.tobytes() + str(a.shape).encode()).hexdigest()
    x = a.astype(np.float64).ravel()
    r = np.random.default_rng(len(x)).standard_normal((3, len(x)))
    return [float(x.sum()), *map(float, r @ x)]


def world_fingerprint(w) -> dict:
    """Integer arrays: digests; float arrays: sum and projections (see STANDARD_WORLD)."""
    r = w.raster
    out = {name: _array_print(a) for name, a in (
        ("heightfield", w.heightfield.z), ("textures", w.textures),
        ("ground_class", r.ground_class), ("top_class", r.top_class), ("height", r.height),
        ("trail_sdf", r.trail_sdf), ("rough", r.rough))}
    for k in sorted(w.meshes):
        for i, a in enumerate(w.meshes[k]):
            out[f"mesh_{k}_{i}"] = _array_print(a)
    for name, route in sorted(w.routes.items()):
        out[f"route_{name}"] = _array_print(route.xy)
    objects = [o.as_dict() for o in w.objects]
    def is_real(v) -> bool:
        return isinstance(v, float) or (
            isinstance(v, (list, tuple)) and all(isinstance(x, float) for x in v))

    numbers = [x for o in objects for v in o.values() if is_real(v) for x in np.ravel(v)]
    rest = [{k: v for k, v in o.items() if not is_real(v)} for o in objects]
    out["objects_numbers"] = _array_print(np.array(numbers))
    out["objects_rest"] = hashlib.sha256(json.dumps(rest).encode()).hexdigest()
    return out


def assert_same_world(got: dict, want: dict) -> None:
    assert got.keys() == want.keys()
    for k, v in want.items():
        if isinstance(v, str):
            assert got[k] == v, k
        else:
            np.testing.assert_allclose(got[k], v, rtol=1e-9, atol=1e-9, err_msg=k)


@pytest.fixture(scope="module")
def base() -> WorldConfig:
    return load_world(DEFAULT_WORLD)


def test_standard_world_is_unchanged(base):
    want = json.loads(STANDARD_WORLD.read_text())
    assert_same_world(world_fingerprint(build_world(base)), want)
    # without appearance a world's dump (ground truth's world.yaml) has no new key
    assert "appearance" not in base.model_dump(mode="json")


def frames_fingerprint(folder: Path) -> dict:
    """Per file of a dataset folder: its SHA-256, or for a JPEG frame its block means (see
    STANDARD_FRAMES), rounded to 0.001 levels."""
    import cv2

    out: dict = {}
    for p in sorted(p for p in folder.rglob("*") if p.is_file()):
        name = p.relative_to(folder).as_posix()
        if p.suffix == ".jpg":
            img = cv2.imread(str(p)).astype(np.float64)
            h, w, c = img.shape
            blocks = img.reshape(h // FRAME_BLOCK, FRAME_BLOCK, w // FRAME_BLOCK, FRAME_BLOCK, c)
            out[name] = np.round(blocks.mean(axis=(1, 3)), 3).tolist()
        else:
            out[name] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def test_short_standard_drive_renders_the_same_frames(tmp_path):
    world = build_world(load_world(DEFAULT_WORLD))
    out = tmp_path / "ds"
    simulate(world, SimConfig(), load_profile("husky_hdl32e_zed2i"), "path1", 5, 2.0, [], out)
    got, want = frames_fingerprint(out), json.loads(STANDARD_FRAMES.read_text())
    assert got.keys() == want.keys()
    assert sum(name.endswith(".jpg") for name in got) == 6
    for name, value in want.items():
        if isinstance(value, str):
            assert got[name] == value, name
        else:
            np.testing.assert_allclose(got[name], value, rtol=0, atol=0.05, err_msg=name)


def test_same_seed_same_world_other_seed_other_world():
    tiny = load_world(TINY_WORLD)
    a, again, b = (generate_world(tiny, s) for s in (11, 11, 12))
    assert a == again and a != b
    wa, wagain, wb = (build_world(c) for c in (a, again, b))
    assert world_digest(wa) == world_digest(wagain)
    assert not np.array_equal(wa.raster.top_class, wb.raster.top_class)
    assert not np.allclose(wa.routes["tiny"].xy[len(wa.routes["tiny"].xy) // 2],
                           wb.routes["tiny"].xy[len(wb.routes["tiny"].xy) // 2])


def _route_trails_connect(cfg: WorldConfig) -> None:
    trails = {t.name: t for t in cfg.trails}
    for route, names in cfg.routes.items():
        for first, second in itertools.pairwise(names):
            assert trails[first].points[-1] == trails[second].points[0], route


def test_generated_parks_vary_within_the_documented_ranges(base):
    v = WorldVariation()
    configs = [generate_world(base, s) for s in range(30)]
    xmin, xmax, ymin, ymax = base.bounds
    for cfg in configs:
        assert {t.name for t in cfg.trails} == {t.name for t in base.trails}
        assert cfg.routes == base.routes
        _route_trails_connect(cfg)
        pts = np.array([p for t in cfg.trails for p in t.points])
        assert (pts[:, 0] > xmin).all() and (pts[:, 0] < xmax).all()
        assert (pts[:, 1] > ymin).all() and (pts[:, 1] < ymax).all()
        for t in cfg.trails:
            assert v.width_low[0] <= t.width[0] <= v.width_low[1]
            assert v.width_span[0] <= t.width[1] - t.width[0] <= v.width_span[1] + 1e-3
            length = catmull_rom(np.array(t.points)).length
            assert all(0 <= a < b <= length for a, b in t.rough)
        assert v.hazards[0] <= len(cfg.hazards) <= v.hazards[1]
        assert v.structures[0] <= len(cfg.structures) <= v.structures[1]
        assert v.random_hills[0] <= cfg.terrain.random_hills <= v.random_hills[1]
        look = cfg.appearance
        assert look is not None and v.sun_elevation[0] <= look.sun_elevation <= v.sun_elevation[1]
        assert np.all(np.abs(np.array(look.tint) - 1) <= v.tint + 1e-4)
        # its dump is a world file that loads back into the same world
        assert WorldConfig.model_validate(yaml.safe_load(yaml.safe_dump(
            cfg.model_dump(mode="json")))) == cfg
    # the draws spread: different layouts, densities, lighting, kinds of structure
    assert len({c.seed for c in configs}) == 30
    assert len({c.trails[1].points[3] for c in configs}) > 20
    assert np.ptp([c.density.trees_per_100m2 for c in configs]) > 0.5
    assert np.ptp([c.appearance.sun_azimuth for c in configs]) > 3.0
    assert {s.kind for c in configs for s in c.structures} == {"bench", "sign"}
    assert {h.kind for c in configs for h in c.hazards} == {"rock", "log"}


@pytest.mark.parametrize("world_seed", [0, 7])
def test_routes_follow_the_trail_in_generated_parks(base, world_seed):
    world = build_world(generate_world(base, world_seed))
    r = world.raster
    for name in ("path1", "path2"):
        route = world.route(name)
        assert 120.0 <= route.length <= 230.0
        j = ((route.xy[:, 0] - r.x0) / r.resolution).astype(int)
        i = ((route.xy[:, 1] - r.y0) / r.resolution).astype(int)
        on = np.isin(r.ground_class[i, j], [TrailClass.TRAIL, TrailClass.ROUGH_TRAIL])
        assert on.mean() > 0.98, name
    kinds = {o.kind for o in world.objects}
    assert {"tree", "bush", "rock", "root"} <= kinds and kinds & {"bench", "sign"}
    assert kinds & {"hazard_rock", "log"}


def test_appearance_changes_the_image_not_the_labels(tiny_world):
    cam_cfg = SimConfig().camera.model_copy(update={"width": 96, "height": 54})
    pose = np.eye(4)
    # optical frame looking along the trail (+x), 1 m above the ground at its start
    pose[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    x0, y0 = tiny_world.route("tiny").xy[5]
    pose[:3, 3] = [x0, y0, float(tiny_world.heightfield.height_at(x0, y0)) + 1.0]
    look = AppearanceConfig(sun_azimuth=-2.0, sun_elevation=0.5, ambient=0.4, diffuse=0.7,
                            haze_distance=60.0, texture_scale=1.3, texture_contrast=0.8,
                            tint=[(1.05, 0.95, 1.0)] * 8)
    frames = [
        cam.render(tiny_world, pose, np.random.default_rng(0))
        for cam in (ZedCamera(cam_cfg), ZedCamera(cam_cfg, appearance=AppearanceConfig()),
                    ZedCamera(cam_cfg, appearance=look))
    ]
    np.testing.assert_array_equal(frames[0].rgb, frames[1].rgb)  # the defaults: standard look
    np.testing.assert_array_equal(frames[0].labels, frames[2].labels)
    assert (frames[0].labels != 255).mean() > 0.3
    diff = np.abs(frames[0].rgb.astype(int) - frames[2].rgb.astype(int))
    assert diff.mean() > 3.0


runner = CliRunner()


def test_cli_world_seed_writes_the_generated_world(tmp_path: Path):
    out = tmp_path / "w.mcap"
    args = ["simulate", "--world", str(TINY_WORLD), "--route", "tiny", "--duration", "0.3",
            "--world-seed", "5", "--out", str(out)]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    saved = load_world(tmp_path / "w.groundtruth" / "world.yaml")
    assert saved == generate_world(load_world(TINY_WORLD), 5)
    assert saved.name == "tiny_w5"
    result = runner.invoke(app, [*args[:-4], "--world-seed", "-1", "--out", str(out)])
    assert result.exit_code != 0 and "Traceback" not in result.output
