"""The procedural hiking-trail world: terrain, trails, obstacles and its ground truth.

Everything is in the world frame (ENU, metres; the simulated odometry frame starts aligned with
it). :func:`build_world` is deterministic from the :class:`~trailmap.sim.config.WorldConfig`
(including its seed). Geometry is kept as triangle meshes, one per class, for ray casting; the
ground truth is a top-down raster of class and height. The parts: :mod:`~trailmap.sim.trails`,
:mod:`~trailmap.sim.heightfield`, :mod:`~trailmap.sim.objects` (with
:mod:`~trailmap.sim.meshes`), :mod:`~trailmap.sim.raster`; parks drawn from a world seed:
:mod:`~trailmap.sim.variation`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import open3d as o3d

from trailmap.sim.config import WorldConfig
from trailmap.sim.heightfield import HeightField, build_heightfield, carve_trails
from trailmap.sim.meshes import raycasting_scene
from trailmap.sim.noise import tileable_textures
from trailmap.sim.objects import WorldObject, place_objects
from trailmap.sim.raster import GroundTruthRaster, build_raster
from trailmap.sim.trails import Polyline, Trail, TrailIndex, build_routes, build_trails


@dataclass
class World:
    """A built world: config, terrain, trails, routes, objects, meshes and ground truth."""

    config: WorldConfig
    heightfield: HeightField
    trails: dict[str, Trail]
    routes: dict[str, Polyline]
    objects: list[WorldObject]
    meshes: dict[int, tuple[np.ndarray, np.ndarray]]  # class id (or -1 terrain) -> (V, T)
    raster: GroundTruthRaster
    textures: np.ndarray  # (C, 256, 256) float32 tileable noise in [0, 1]
    _scene: object = field(default=None, repr=False)
    geometry_class: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __getstate__(self) -> dict:
        """Picklable (for a renderer process): the Open3D scene is rebuilt on first use."""
        state = dict(self.__dict__)
        state["_scene"] = None
        state.pop("texture_levels", None)
        return state

    @cached_property
    def texture_levels(self) -> np.ndarray:
        """Textures quantised to 32 levels (int32), for colour lookup tables."""
        return np.minimum((self.textures * 32).astype(np.int32), 31)

    @property
    def scene(self) -> o3d.t.geometry.RaycastingScene:
        """Open3D ray-casting scene; geometry id -> class via ``geometry_class`` (-1 = terrain)."""
        if self._scene is None:
            self._scene, self.geometry_class = raycasting_scene(self.meshes)
        return self._scene

    def route(self, name: str) -> Polyline:
        try:
            return self.routes[name]
        except KeyError:
            known = ", ".join(sorted(self.routes))
            from trailmap.errors import InputError

            raise InputError(f"unknown route {name!r}; this world has: {known}") from None


def build_world(cfg: WorldConfig) -> World:
    """Build the world of ``cfg`` (deterministic from ``cfg.seed``)."""
    seeds = np.random.SeedSequence(cfg.seed).spawn(6)
    rng_terrain, rng_trails, rng_carve, rng_objects, rng_raster, rng_tex = (
        np.random.default_rng(s) for s in seeds
    )
    hf = build_heightfield(cfg, rng_terrain)
    trails = build_trails(cfg, rng_trails)
    index = TrailIndex(trails)
    hf = carve_trails(hf, index, cfg, rng_carve)
    objects, meshes = place_objects(cfg, hf, trails, index, rng_objects)
    raster = build_raster(cfg, hf, index, meshes, rng_raster)
    all_meshes = {-1: hf.mesh(), **meshes}
    return World(
        config=cfg,
        heightfield=hf,
        trails=trails,
        routes=build_routes(cfg, trails),
        objects=objects,
        meshes=all_meshes,
        raster=raster,
        textures=tileable_textures(rng_tex),
    )

