"""The Embree alternative to :mod:`.raycast`, kept for the benchmark comparison only.

The scene is tessellated with trimesh templates (boxes: 12 triangles, cylinders: 16 sides,
ellipsoids: icospheres with 2 subdivisions, ground: a 2 m height-field mesh around the sensor)
and rebuilt per frame (objects move), then cast with embreex (Intel Embree 4). Needs
``embreex`` and ``trimesh``, imported only here; the simulator itself does not use this module.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from .raycast import GROUND_ID, Hits, RayGrid
from .world import Scene


@lru_cache(maxsize=None)
def _templates() -> dict[str, np.ndarray]:
    import trimesh

    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))  # unit half extents
    cyl = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=16)
    cyl.apply_translation((0, 0, 0.5))  # z in [0, 1]
    ico = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    return {k: m.vertices[m.faces] for k, m in (("box", box), ("cyl", cyl), ("ell", ico))}  # [T, 3, 3]


def scene_triangles(scene: Scene, origin: np.ndarray, radius: float, cell: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """``[T, 3, 3]`` float32 world triangles of everything within ``radius`` of ``origin`` and
    ``[T]`` int64 global primitive index per triangle (:data:`GROUND_ID` for the ground)."""
    tpl = _templates()
    near = np.flatnonzero(np.linalg.norm(scene.centers() - origin, axis=1) - scene.radii() < radius)
    nb, nc, _ = scene.counts
    tris, owner = [], []
    b = near[near < nb]
    if b.size:
        c, s = np.cos(scene.box_yaw[b])[:, None, None], np.sin(scene.box_yaw[b])[:, None, None]
        v = tpl["box"][None] * scene.box_half[b][:, None, None, :]
        rot = np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1], v[..., 2]], axis=-1)
        tris.append((rot + scene.box_center[b][:, None, None, :]).reshape(-1, 3, 3))
        owner.append(np.repeat(b, len(tpl["box"])))
    cy = near[(near >= nb) & (near < nb + nc)] - nb
    if cy.size:
        scale = np.column_stack([scene.cyl_r[cy], scene.cyl_r[cy], scene.cyl_z[cy, 1] - scene.cyl_z[cy, 0]])
        off = np.column_stack([scene.cyl_xy[cy], scene.cyl_z[cy, 0]])
        tris.append((tpl["cyl"][None] * scale[:, None, None, :] + off[:, None, None, :]).reshape(-1, 3, 3))
        owner.append(np.repeat(cy + nb, len(tpl["cyl"])))
    el = near[near >= nb + nc] - nb - nc
    if el.size:
        tris.append((tpl["ell"][None] * scene.ell_axes[el][:, None, None, :]
                     + scene.ell_center[el][:, None, None, :]).reshape(-1, 3, 3))
        owner.append(np.repeat(el + nb + nc, len(tpl["ell"])))
    # ground: a height-field mesh on a square around the sensor
    n = int(np.ceil(2 * radius / cell))
    xs = origin[0] - radius + cell * np.arange(n + 1)
    ys = origin[1] - radius + cell * np.arange(n + 1)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    gz = scene.ground.height(gx, gy)
    p = np.stack([gx, gy, gz], axis=-1)
    a, b_, c_, d_ = p[:-1, :-1], p[1:, :-1], p[1:, 1:], p[:-1, 1:]
    ground = np.concatenate([np.stack([a, b_, c_], axis=2).reshape(-1, 3, 3),
                             np.stack([a, c_, d_], axis=2).reshape(-1, 3, 3)])
    tris.append(ground)
    owner.append(np.full(len(ground), GROUND_ID, np.int64))
    return np.concatenate(tris).astype(np.float32), np.concatenate(owner).astype(np.int64)


class EmbreeCaster:
    """Nearest-hit casting of a :class:`RayGrid` with Embree (first hit only, no porosity)."""

    def __init__(self, scene: Scene, origin: np.ndarray, radius: float):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.triangles, self.owner = scene_triangles(scene, origin, radius)
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self.scene, self.triangles)

    def cast(self, origin: np.ndarray, rot: np.ndarray, grid: RayGrid, t_min: float, t_max: float) -> Hits:
        d = (grid.directions @ rot.T).astype(np.float32)
        o = np.broadcast_to(origin.astype(np.float32), d.shape).copy()
        res = self.scene.run(o, d, output=1)
        t = res["tfar"].astype(np.float64)
        prim_id = res["primID"]
        hit = (prim_id >= 0) & (t > t_min) & (t <= t_max)
        rays = np.flatnonzero(hit)
        return Hits(rays, t[rays], self.owner[prim_id[rays]])
