"""Triangle-mesh primitives of the world's objects (numpy vertices (N, 3), triangles (M, 3))
and the Open3D ray-casting scene built from them (world frame, metres)."""

from __future__ import annotations

import numpy as np
import open3d as o3d


def _o3d_arrays(mesh: o3d.geometry.TriangleMesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).copy()


def _rotation_to(axis: np.ndarray) -> np.ndarray:
    """Rotation taking +z onto unit vector ``axis``."""
    z = np.array([0.0, 0.0, 1.0])
    a = axis / np.linalg.norm(axis)
    v = np.cross(z, a)
    c = float(z @ a)
    if np.linalg.norm(v) < 1e-9:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * (1 / (1 + c))


def cylinder(p0, p1, radius: float, resolution: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder from point ``p0`` to ``p1``."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    v, t = _o3d_arrays(
        o3d.geometry.TriangleMesh.create_cylinder(radius, np.linalg.norm(axis), resolution, 1)
    )
    v = v @ _rotation_to(axis).T + (p0 + p1) / 2
    return v, t


def ellipsoid(
    center, radii, rng: np.random.Generator, bumpiness: float = 0.0, subdivisions: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """A (bumpy) ellipsoid around ``center`` with semi-axes ``radii``."""
    v, t = _o3d_arrays(o3d.geometry.TriangleMesh.create_icosahedron(1.0))
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(t))
    mesh = mesh.subdivide_loop(subdivisions)
    v, t = _o3d_arrays(mesh)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    if bumpiness:
        v *= 1 + bumpiness * rng.uniform(-1, 1, (len(v), 1))
    return v * np.asarray(radii) + np.asarray(center), t


def box(center, size, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box of ``size`` (x, y, z) rotated by ``yaw`` about z."""
    v, t = _o3d_arrays(o3d.geometry.TriangleMesh.create_box(*size))
    v = v - np.asarray(size) / 2
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return v @ rot.T + np.asarray(center), t


def merge(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate meshes."""
    if not parts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    verts, tris, offset = [], [], 0
    for v, t in parts:
        verts.append(v)
        tris.append(t + offset)
        offset += len(v)
    return np.concatenate(verts), np.concatenate(tris)


def raycasting_scene(meshes: dict[int, tuple[np.ndarray, np.ndarray]]):
    """An Open3D scene of ``meshes`` and the class of each geometry id (last entry: a miss)."""
    scene = o3d.t.geometry.RaycastingScene()
    classes = []
    for cid, (v, t) in meshes.items():
        scene.add_triangles(
            o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(t.astype(np.uint32))
        )
        classes.append(cid)
    return scene, np.array([*classes, 255], dtype=np.int64)

