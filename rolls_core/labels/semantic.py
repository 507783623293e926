"""Semantic ground truth for real bags: a per-point ``label`` field of the LiDAR cloud.

Real datasets labelled with SemanticKITTI tools (point-labeler) store per point a uint32 whose
lower 16 bits are the semantic id and upper 16 bits the instance id. :data:`SEMANTIC_KITTI`
maps those ids to the rolls classes (DESIGN.md section 4: 0 unlabeled, 1 ground,
2 building/wall, 3 vehicle, 4 pedestrian, 5 vegetation, 6 pole); another dataset brings its
own table as a YAML mapping ``{raw_id: class}`` (:func:`load_label_table`). Ids not in the table
are 0 (unlabeled).

:func:`lidar_label_gt_points` turns labelled LiDAR points into the simulator's ground-truth
form (occupied voxel centres + class, ``[M, 4]``), so :func:`rolls_core.data.cache.occupancy_gt`
makes ``occ_gt`` / ``bev_labels`` from either source with the same rules. A voxel's class is
the majority of its labelled points (unlabeled points vote only where nothing else does: such
a voxel stays occupied-unlabeled, 255 in ``occ_gt``); ties go to the smaller class id.
Unlike the simulator's GT, LiDAR only knows the voxels it hit: everything else reads as free.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import RollsError
from ..grid import GridSpec

# SemanticKITTI semantic ids (semantic-kitti.yaml "labels") -> rolls classes
SEMANTIC_KITTI: dict[int, int] = {
    0: 0, 1: 0,  # unlabeled, outlier
    10: 3, 11: 3, 13: 3, 15: 3, 16: 3, 18: 3, 20: 3,  # car, bicycle, bus, motorcycle, on-rails, truck, other-vehicle
    30: 4, 31: 4, 32: 4,  # person, bicyclist, motorcyclist (the rider is the person)
    40: 1, 44: 1, 48: 1, 49: 1, 60: 1, 72: 1,  # road, parking, sidewalk, other-ground, lane-marking, terrain
    50: 2, 51: 2, 52: 2,  # building, fence, other-structure
    70: 5, 71: 5,  # vegetation, trunk
    80: 6, 81: 6,  # pole, traffic-sign
    99: 0,  # other-object
    252: 3, 253: 4, 254: 4, 255: 4, 256: 3, 257: 3, 258: 3, 259: 3,  # moving-*: car, bicyclist, person,
}                                                                     # motorcyclist, on-rails, bus, truck, other
NUM_IDS = 1 << 16  # semantic ids are the lower 16 bits


def label_lut(table: dict[int, int] | None = None) -> np.ndarray:
    """``[65536]`` uint8 lookup table raw semantic id -> rolls class (``SEMANTIC_KITTI`` by default)."""
    table = SEMANTIC_KITTI if table is None else table
    lut = np.zeros(NUM_IDS, np.uint8)
    for raw, cls in table.items():
        try:
            raw, cls = int(raw), int(cls)
        except (TypeError, ValueError) as exc:
            raise RollsError(f"label table: entry {raw!r}: {cls!r} is not integer -> integer") from exc
        if not 0 <= raw < NUM_IDS or not 0 <= cls <= 254:
            raise RollsError(f"label table: entry {raw}: {cls} out of range (raw id 0..65535, class 0..254)")
        lut[raw] = cls
    return lut


def load_label_table(path: str | Path) -> dict[int, int]:
    """A YAML mapping ``{raw_id: class}`` (``yaml.safe_load``), validated by :func:`label_lut`."""
    from ..config import load_yaml

    table = load_yaml(path)
    try:
        label_lut(table)
    except RollsError as exc:
        raise RollsError(f"{path}: {exc}") from exc
    return {int(k): int(v) for k, v in table.items()}


def map_point_labels(raw, lut: np.ndarray | None = None, name: str = "label") -> np.ndarray:
    """``[N]`` uint8 rolls classes of the per-point ``raw`` labels (any integer dtype, or floats
    holding integers, as a PointCloud2 decoder may hand them over); instance bits are dropped."""
    lut = label_lut() if lut is None else lut
    a = np.asarray(raw).reshape(-1)
    if a.dtype.kind == "f":
        if not np.isfinite(a).all() or (a != np.round(a)).any() or (a < 0).any():
            raise RollsError(f"LiDAR {name} field: labels must be non-negative integers")
        a = a.astype(np.int64)
    elif a.dtype.kind not in "iu":
        raise RollsError(f"LiDAR {name} field: expected integer labels, got dtype {a.dtype}")
    elif a.dtype.kind == "i" and a.size and a.min() < 0:
        raise RollsError(f"LiDAR {name} field: negative label {int(a.min())}")
    return lut[a.astype(np.int64) & (NUM_IDS - 1)]


def lidar_label_gt_points(points, classes, grid: GridSpec) -> np.ndarray:
    """``[M, 4]`` float32 centres (grid frame) + class of the voxels hit by ``points [N, >=3]``
    with ``classes [N]`` (rolls ids); majority vote per voxel (module docstring)."""
    p = np.asarray(points, dtype=np.float64)
    c = np.asarray(classes).reshape(-1).astype(np.int64)
    if p.ndim != 2 or p.shape[1] < 3 or p.shape[0] != c.shape[0]:
        raise RollsError(f"lidar_label_gt_points: need points [N, >=3] and classes [N], got {p.shape} and {c.shape}")
    keep = grid.in_bounds(p) & np.isfinite(p[:, :3]).all(axis=1)
    idx = grid.point_to_index(p[keep])
    c = c[keep]
    nx, ny, nz = grid.shape
    flat = (idx[:, 0] * ny + idx[:, 1]) * nz + idx[:, 2]
    # votes per (voxel, class); unlabeled (0) counts only as a last resort
    pair, count = np.unique(flat * 256 + c, return_counts=True)
    vox, cls = pair // 256, pair % 256
    score = np.where(cls == 0, 0, count.astype(np.int64) * 256 + (255 - cls))  # more votes, then smaller id
    order = np.lexsort((-score, vox))  # by voxel, best score first
    first = np.ones(order.size, bool)
    first[1:] = vox[order][1:] != vox[order][:-1]
    best = order[first]
    ijk = np.stack(np.unravel_index(vox[best], (nx, ny, nz)), axis=1)
    return np.c_[grid.index_to_center(ijk), cls[best]].astype(np.float32)
