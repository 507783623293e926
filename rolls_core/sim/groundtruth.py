"""True semantic occupancy of the grid (``/eval/occupancy_gt``), in the grid frame (base_footprint or LiDAR).

A voxel is occupied by a primitive when its centre lies inside the primitive grown by half a
voxel (so thin walls and poles are not missed), and by the ground when the ground surface
passes through it (the surface layer, not the solid below). Where several classes meet, the
rarer, smaller class wins (pedestrian > vehicle > pole > vegetation > building > ground).
Occluded voxels are included: this is the world, not what a sensor saw.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from ..grid import GridSpec
from .world import BUILDING, GROUND, PEDESTRIAN, POLE, VEGETATION, VEHICLE, Scene

GT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "u1")])
_RANK = np.zeros(7, np.int64)
for _rank, _label in enumerate((GROUND, BUILDING, VEGETATION, POLE, VEHICLE, PEDESTRIAN), start=1):
    _RANK[_label] = _rank
_LABEL_OF_RANK = np.zeros(7, np.uint8)
_LABEL_OF_RANK[_RANK] = np.arange(7)


@lru_cache(maxsize=4)
def _grid_tables(grid: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    """``[V, 3]`` float64 voxel centres (grid frame) and ``[X, Y, Z]`` flat voxel ids."""
    return grid.voxel_centers().reshape(-1, 3).astype(np.float64), np.arange(grid.num_voxels).reshape(grid.shape)


def occupancy_labels(scene: Scene, origin: np.ndarray, rot: np.ndarray, grid: GridSpec) -> np.ndarray:
    """``[X, Y, Z]`` uint8 semantic occupancy (0 free) of ``grid`` placed at the pose
    ``(origin [3], rot [3, 3])`` of its frame in the world."""
    shape = np.array(grid.shape)
    vox, lower = grid.voxel, grid.lower
    half_v = 0.5 * float(vox.max())
    rank = np.zeros(grid.num_voxels, np.int64)
    centres_local, ids = _grid_tables(grid)
    centres = (rot @ centres_local.T).T + origin  # [V, 3] world (BLAS path, see ego.rotate)

    if scene.num_primitives:
        local = (scene.corners() - origin) @ rot  # [K, 8, 3] grid frame
        lo = np.maximum(np.floor((local.min(axis=1) - half_v - lower) / vox).astype(np.int64), 0)
        hi = np.minimum(np.floor((local.max(axis=1) + half_v - lower) / vox).astype(np.int64), shape - 1)
        touching = np.flatnonzero(np.all(hi >= lo, axis=1))
        if touching.size:
            # a few dozen primitives touch the grid: slice each one's voxel block of ids
            blocks = [ids[lo[p, 0]:hi[p, 0] + 1, lo[p, 1]:hi[p, 1] + 1, lo[p, 2]:hi[p, 2] + 1].ravel()
                      for p in touching]
            owner = np.repeat(touching, [len(b) for b in blocks])
            flat = np.concatenate(blocks)
            inside = _inside(scene, owner, centres[flat], half_v)
            np.maximum.at(rank, flat[inside], _RANK[scene.label[owner[inside]]])

    # ground surface layer, only for voxels within the ground's height bounds
    radius = float(np.linalg.norm(grid.upper - grid.lower))
    zmin, zmax = scene.ground.bounds_near(origin[0], origin[1], radius)
    band = np.flatnonzero((centres[:, 2] > zmin - half_v) & (centres[:, 2] < zmax + half_v))
    c = centres[band]
    gz = scene.ground.height(c[:, 0], c[:, 1])
    gx, gy = scene.ground.gradient(c[:, 0], c[:, 1])
    tol = half_v * (1.0 + np.abs(gx) + np.abs(gy))  # a sloped surface crosses more of a voxel column
    sel = band[np.abs(c[:, 2] - gz) <= tol]
    rank[sel] = np.maximum(rank[sel], _RANK[GROUND])
    return _LABEL_OF_RANK[rank].reshape(grid.shape)


def _inside(scene: Scene, prim: np.ndarray, p: np.ndarray, grow: float) -> np.ndarray:
    """``[M]`` bool: world point ``p [M, 3]`` is inside primitive ``prim [M]`` grown by ``grow`` m."""
    nb, nc, _ = scene.counts
    out = np.zeros(len(prim), bool)
    sel = np.flatnonzero(prim < nb)
    if sel.size:
        li = prim[sel]
        c, s = np.cos(scene.box_yaw[li]), np.sin(scene.box_yaw[li])
        q = p[sel] - scene.box_center[li]
        ql = np.column_stack([c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1], q[:, 2]])
        out[sel] = np.all(np.abs(ql) <= scene.box_half[li] + grow, axis=1)
    sel = np.flatnonzero((prim >= nb) & (prim < nb + nc))
    if sel.size:
        li = prim[sel] - nb
        rho = np.linalg.norm(p[sel, :2] - scene.cyl_xy[li], axis=1)
        out[sel] = (rho <= scene.cyl_r[li] + grow) & (p[sel, 2] >= scene.cyl_z[li, 0] - grow) & \
            (p[sel, 2] <= scene.cyl_z[li, 1] + grow)
    sel = np.flatnonzero(prim >= nb + nc)
    if sel.size:
        li = prim[sel] - nb - nc
        q = (p[sel] - scene.ell_center[li]) / (scene.ell_axes[li] + grow)
        out[sel] = np.einsum("ij,ij->i", q, q) <= 1.0
    return out


def occupancy_points(labels: np.ndarray, grid: GridSpec) -> np.ndarray:
    """``[N]`` GT_DTYPE centres (grid frame) and labels of the occupied voxels of ``labels [X, Y, Z]``."""
    idx = np.argwhere(labels > 0)
    out = np.empty(len(idx), GT_DTYPE)
    c = grid.index_to_center(idx)
    out["x"], out["y"], out["z"] = c[:, 0], c[:, 1], c[:, 2]
    out["label"] = labels[idx[:, 0], idx[:, 1], idx[:, 2]]
    return out
