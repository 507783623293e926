"""True semantic occupancy of the grid (``/eval/occupancy_gt``), in the grid (LiDAR) frame.

A voxel is occupied by a primitive when its centre lies inside the primitive grown by half a
voxel (so thin walls and poles are not missed), and by the ground when the ground surface
passes through it (the surface layer, not the solid below). Where several classes meet, the
rarer, smaller class wins (pedestrian > vehicle > pole > vegetation > building > ground).
Occluded voxels are included: this is the world, not what a sensor saw.
"""
from __future__ import annotations

import numpy as np

from ..grid import GridSpec
from .world import BUILDING, GROUND, PEDESTRIAN, POLE, VEGETATION, VEHICLE, Scene

GT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "u1")])
_RANK = np.zeros(7, np.int64)
for _rank, _label in enumerate((GROUND, BUILDING, VEGETATION, POLE, VEHICLE, PEDESTRIAN), start=1):
    _RANK[_label] = _rank
_LABEL_OF_RANK = np.zeros(7, np.uint8)
_LABEL_OF_RANK[_RANK] = np.arange(7)


def occupancy_labels(scene: Scene, origin: np.ndarray, rot: np.ndarray, grid: GridSpec) -> np.ndarray:
    """``[X, Y, Z]`` uint8 semantic occupancy (0 free) of ``grid`` placed at the pose
    ``(origin [3], rot [3, 3])`` of its frame in the world."""
    shape = np.array(grid.shape)
    vox, lower = grid.voxel, grid.lower
    half_v = 0.5 * float(vox.max())
    rank = np.zeros(grid.num_voxels, np.int64)

    k = scene.num_primitives
    if k:
        local = (scene.corners() - origin) @ rot  # [K, 8, 3] grid frame
        lo = np.floor((local.min(axis=1) - half_v - lower) / vox).astype(np.int64)
        hi = np.floor((local.max(axis=1) + half_v - lower) / vox).astype(np.int64)
        lo = np.maximum(lo, 0)
        hi = np.minimum(hi, shape - 1)
        ext = np.maximum(hi - lo + 1, 0)
        count = ext.prod(axis=1)
        total = int(count.sum())
        if total:
            owner = np.repeat(np.arange(k), count)
            off = np.arange(total, dtype=np.int64) - (np.cumsum(count) - count)[owner]
            e = ext[owner]
            idx = lo[owner] + np.column_stack([off // (e[:, 1] * e[:, 2]), (off // e[:, 2]) % e[:, 1], off % e[:, 2]])
            centre_w = grid.index_to_center(idx) @ rot.T + origin
            inside = _inside(scene, owner, centre_w, half_v)
            flat = np.ravel_multi_index(idx[inside].T, grid.shape)
            np.maximum.at(rank, flat, _RANK[scene.label[owner[inside]]])

    # ground surface layer, only for voxels within the ground's height bounds
    centres = grid.voxel_centers().reshape(-1, 3).astype(np.float64) @ rot.T + origin
    radius = float(np.linalg.norm(grid.upper - grid.lower))
    zmin, zmax = scene.ground.bounds_near(origin[0], origin[1], radius)
    band = np.flatnonzero((centres[:, 2] > zmin - half_v) & (centres[:, 2] < zmax + half_v))
    c = centres[band]
    gz = scene.ground.height(c[:, 0], c[:, 1])
    gx, gy = scene.ground.gradient(c[:, 0], c[:, 1])
    tol = half_v * (1.0 + np.abs(gx) + np.abs(gy))  # a sloped surface crosses more of a voxel column
    on = np.abs(c[:, 2] - gz) <= tol
    sel = band[on]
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
