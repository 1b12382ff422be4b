"""The procedural world: determinism, the features the paper's study needs, ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from trailmap.classes import TrailClass
from trailmap.errors import ConfigError, InputError
from trailmap.sim.config import WorldConfig, load_world
from trailmap.sim.world import build_world

from .conftest import REPO, TINY_WORLD

DEFAULT_WORLD = REPO / "configs" / "worlds" / "trail_park.yaml"


@pytest.fixture(scope="module")
def park():
    return build_world(load_world(DEFAULT_WORLD))


def test_same_config_same_world(tiny_world):
    again = build_world(load_world(TINY_WORLD))
    np.testing.assert_array_equal(again.raster.top_class, tiny_world.raster.top_class)
    np.testing.assert_array_equal(again.raster.height, tiny_world.raster.height)
    for cid, (v, t) in tiny_world.meshes.items():
        np.testing.assert_array_equal(again.meshes[cid][0], v)
        np.testing.assert_array_equal(again.meshes[cid][1], t)
    assert [o.as_dict() for o in again.objects] == [o.as_dict() for o in tiny_world.objects]


def test_other_seed_other_world():
    cfg = load_world(TINY_WORLD)
    other = build_world(WorldConfig.model_validate({**cfg.model_dump(), "seed": cfg.seed + 1}))
    base = build_world(cfg)
    assert not np.array_equal(other.raster.top_class, base.raster.top_class)


def test_routes_have_the_papers_lengths(park):
    assert {"path1", "path2"} <= set(park.routes)
    for name in ("path1", "path2"):
        assert 140.0 <= park.routes[name].length <= 190.0, name


def test_terrain_slopes_stay_moderate(park):
    # hills up to about 15 deg (measured on a 1 m grid, i.e. without the mesh's fine roughness)
    z = park.heightfield.z[::4, ::4]
    gy, gx = np.gradient(z, park.heightfield.resolution * 4)
    slope = np.degrees(np.arctan(np.hypot(gx, gy)))
    assert 6.0 < slope.max() < 16.5


def test_trails_width_turns_and_switchback(park):
    for trail in park.trails.values():
        assert trail.width.min() >= 1.0 - 1e-9 and trail.width.max() <= 1.5 + 1e-9
    # a switchback: the route's heading reverses (> 120 deg within 15 m) several times
    route = park.routes["path2"]
    heading = np.unwrap(park.routes["path2"].heading(route.s))
    step = int(15.0 / (route.s[1] - route.s[0]))
    swings = np.abs(heading[step:] - heading[:-step])
    reversals = np.flatnonzero(np.diff((swings > np.radians(120)).astype(int)) == 1)
    assert len(reversals) >= 2
    assert any(t.rough.any() for t in park.trails.values())


def test_objects_of_every_kind(park):
    kinds = {o.kind for o in park.objects}
    assert {"tree", "bush", "rock", "root", "hazard_rock", "log"} <= kinds
    assert kinds & {"bench", "sign"}
    bushes = [o.height for o in park.objects if o.kind == "bush"]
    assert 0.4 <= min(bushes) and max(bushes) <= 1.5
    assert any(
        o.axis is not None and o.axis[2] < np.cos(np.radians(4))
        for o in park.objects
        if o.kind == "tree"
    ), "some trees lean"


def test_hazards_block_the_trail_and_roots_cross_it(park):
    r = park.raster
    for obj in park.objects:
        if obj.kind in ("hazard_rock", "log"):
            trail = park.trails[obj.trail]
            d = np.hypot(*(trail.line.xy - [obj.x, obj.y]).T).min()
            assert d < 0.05 and not obj.traversable
            i, j, _ = r.cell(obj.x, obj.y)
            assert r.height[i, j] - r.ground_height[i, j] > 0.25
    roots = [o for o in park.objects if o.kind == "root"]
    assert len(roots) > 10 and all(o.traversable for o in roots)
    i, j, _ = r.cell(np.array([o.x for o in roots]), np.array([o.y for o in roots]))
    assert np.mean(r.top_class[i, j] == TrailClass.ROOT) > 0.8


def test_shortcut_clearing_is_free_grass(park):
    for c in park.config.clearings:
        r = park.raster
        xs, ys = np.meshgrid(
            np.linspace(c.x - c.radius, c.x + c.radius, 60),
            np.linspace(c.y - c.radius, c.y + c.radius, 60),
        )
        inside = np.hypot(xs - c.x, ys - c.y) < c.radius * 0.9
        i, j, _ = r.cell(xs[inside], ys[inside])
        top = r.top_class[i, j]
        assert np.isin(
            top, [TrailClass.GRASS, TrailClass.TRAIL, TrailClass.ROUGH_TRAIL, TrailClass.ROOT]
        ).all()


def test_raster_matches_objects(tiny_world):
    r = tiny_world.raster
    assert r.resolution <= 0.1
    for obj in tiny_world.objects:
        if obj.kind == "tree" and obj.axis[2] > 0.999:
            i, j, _ = r.cell(obj.x, obj.y)
            assert r.top_class[i, j] == TrailClass.TREE_TRUNK
            assert r.height[i, j] > r.ground_height[i, j] + 5.0


def test_unknown_route_is_a_clear_error(tiny_world):
    with pytest.raises(InputError, match=r"unknown route 'nope'.*tiny"):
        tiny_world.route("nope")


def test_malformed_world_configs(tmp_path):
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("trails: [\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_world(bad_yaml)
    bad_value = tmp_path / "value.yaml"
    bad_value.write_text("trails: [{name: a, points: [[0, 0], [1, 1]]}]\nroutes: {r: [b]}\n")
    with pytest.raises(ConfigError, match="unknown trails"):
        load_world(bad_value)
    with pytest.raises(ConfigError, match="not found"):
        load_world(tmp_path / "missing.yaml")
