"""Semantic ground truth for real bags: a per-point ``label`` field of the LiDAR cloud.

Real datasets labelled with SemanticKITTI tools (point-labeler) store per point a uint32 whose
lower 16 bits are the semantic id and upper 16 bits the instance id. :data:`SEMANTIC_KITTI`
maps those ids to the rolls classes (DESIGN.md section 4: 0 unlabeled, 1 ground,
2 building/wall, 3 vehicle, 4 pedestrian, 5 vegetation, 6 pole); another dataset brings its
own table as a YAML mapping ``{raw_id: class}`` (:func:`load_label_table`). Ids not in the table
are 0 (unlabeled).

:func:`lidar_label_gt_points` turns labelled LiDAR points into the simulator's ground-truth
form (occupied voxel centres + class, ``[M, 4]``), so :func:`rolls_core.labels.frame.occupancy_gt`
makes ``occ_gt`` / ``bev_labels`` from either source with the same rules. A voxel's class is
the majority of its labelled points (unlabeled points vote only where nothing else does: such
a voxel stays occupied-unlabeled, 255 in ``occ_gt``); ties go to the smaller class id.
Unlike the simulator's GT, LiDAR only knows what it observed: the voxels it hit and, by
:func:`observed_free`, the voxels its rays passed through. Everything else is :data:`UNKNOWN`
(254), which no loss and no metric counts (:func:`rolls_core.labels.frame.lidar_occupancy_gt`).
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
UNKNOWN = 254  # occ_gt / bev_labels: not observed by the LiDAR; ignored by every loss and metric
OCCUPIED_UNLABELED = 255  # occ_gt / bev_labels: occupied, class unknown; ignored by the semantic loss
MAX_CLASS = 253  # class ids a table may produce: 254 and 255 are reserved
TABLES = ("semantic_kitti", "rolls")  # built-in names of data.label_table (else a YAML path)


def label_lut(table: dict[int, int] | None = None) -> np.ndarray:
    """``[65536]`` uint8 lookup table raw semantic id -> rolls class (``SEMANTIC_KITTI`` by default)."""
    table = SEMANTIC_KITTI if table is None else table
    lut = np.zeros(NUM_IDS, np.uint8)
    for raw, cls in table.items():
        try:
            raw, cls = int(raw), int(cls)
        except (TypeError, ValueError) as exc:
            raise RollsError(f"label table: entry {raw!r}: {cls!r} is not integer -> integer") from exc
        if not 0 <= raw < NUM_IDS or not 0 <= cls <= MAX_CLASS:
            raise RollsError(f"label table: entry {raw}: {cls} out of range (raw id 0..65535, class 0..{MAX_CLASS})")
        lut[raw] = cls
    return lut


def load_label_table(path: str | Path) -> dict[int, int]:
    """A YAML mapping ``{raw_id: class}`` (``yaml.safe_load``), validated by :func:`label_lut`."""
    from ..config import load_yaml

    table = load_yaml(path)
    if not isinstance(table, dict) or not table:
        raise RollsError(f"{path}: label table must be a non-empty YAML mapping {{raw_id: class}}, "
                         f"got {type(table).__name__}")
    try:
        label_lut(table)
    except RollsError as exc:
        raise RollsError(f"{path}: {exc}") from exc
    return {int(k): int(v) for k, v in table.items()}


def table_lut(spec: str) -> np.ndarray:
    """The ``[65536]`` lookup table of a ``data.label_table`` value: ``semantic_kitti``
    (:data:`SEMANTIC_KITTI`), ``rolls`` (ids already rolls classes: identity up to
    :data:`MAX_CLASS`, e.g. the simulator's uint8 LiDAR labels; the reserved 254 / 255 -> 0), or
    the path of a YAML table (:func:`load_label_table`)."""
    if spec == "semantic_kitti":
        return label_lut(SEMANTIC_KITTI)
    if spec == "rolls":
        return label_lut({i: i for i in range(MAX_CLASS + 1)})
    return label_lut(load_label_table(spec))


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
    p = np.asarray(points)
    c = np.asarray(classes).reshape(-1)
    if p.ndim != 2 or p.shape[1] < 3 or p.shape[0] != c.shape[0]:
        raise RollsError(f"lidar_label_gt_points: need points [N, >=3] and classes [N], got {p.shape} and {c.shape}")
    if p.dtype.kind != "f":
        p = p.astype(np.float64)
    keep = grid.in_bounds(p)  # in the points' own dtype (no float64 copy of the scan); NaN / Inf rows fail it
    idx = grid.point_to_index(p[keep, :3])
    c = c[keep].astype(np.int64)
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


def observed_free(points, origin, grid: GridSpec, rng: np.random.Generator, max_rays: int = 16384,
                  free_margin: float = 0.4, ground=None) -> np.ndarray:
    """``[X, Y, Z]`` bool: voxels a LiDAR ray passed through before its return (observed free).

    Up to ``max_rays`` rays (a random subset of ``points [N, >=3]``, grid frame, m) from
    ``origin [3]`` are clipped to the grid box and sampled every ``step`` = half the smallest
    voxel edge (one random phase per ray, so no voxel row is systematically skipped), from the
    origin to ``free_margin`` metres before the return (range noise, and a return that grazes
    a voxel's neighbour). Rays descending onto a return flagged ``ground [N]`` (bool, e.g. class
    1) stop one voxel height above it instead: a grazing ray crosses the voxel layer that holds
    the ground surface metres before it hits it, and that voxel is occupied.
    All rays at once: one ragged ``[S]`` sample array, no Python loop. A voxel a ray only clips
    at a corner between two samples stays unobserved (conservative).
    """
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] < 3:
        raise RollsError(f"observed_free: points must be [N, >=3], got shape {p.shape}")
    nx, ny, nz = grid.shape
    free = np.zeros(nx * ny * nz, bool)
    c = np.asarray(origin, np.float64).reshape(3)
    p = p[:, :3]
    g = np.zeros(p.shape[0], bool) if ground is None else np.asarray(ground, bool).reshape(-1)
    if g.shape[0] != p.shape[0]:
        raise RollsError(f"observed_free: ground needs one flag per point, got {g.shape[0]} for {p.shape[0]}")
    if p.shape[0] > max_rays:
        pick = rng.choice(p.shape[0], max_rays, replace=False)
        p, g = p[pick], g[pick]
    v = p.astype(np.float64) - c
    d = np.sqrt((v * v).sum(1))
    ok = np.isfinite(d) & (d > free_margin)
    v, d, g = v[ok], d[ok], g[ok]
    if d.size == 0:
        return free.reshape(nx, ny, nz)
    u = v / d[:, None]
    lo, hi = grid.lower, grid.upper
    with np.errstate(divide="ignore", invalid="ignore"):  # axis-parallel rays: +-inf slabs
        ta, tb = (lo - c) / u, (hi - c) / u
        near, far = np.fmin(ta, tb), np.fmax(ta, tb)  # fmin/fmax: 0/0 (origin on a face) is no constraint
    near = np.where(np.isnan(near), -np.inf, near).max(1)
    far = np.where(np.isnan(far), np.inf, far).min(1)
    t0 = np.maximum(near, 0.0)
    margin = np.full(d.shape, float(free_margin))
    down = g & (u[:, 2] < 0)
    margin[down] = np.maximum(margin[down], grid.voxel[2] / -u[down, 2])  # z(t) >= z_hit + vz
    t1 = np.minimum(far, d - margin)
    step = float(grid.voxel.min()) / 2.0
    # sample k of a ray sits at t0 + (k + phase) * step; n = how many of them fall before t1
    phase = rng.random(d.size)
    n = np.ceil((t1 - t0) / step - phase).astype(np.int64)
    keep = n > 0
    if not keep.any():
        return free.reshape(nx, ny, nz)
    n = n[keep]
    start = np.repeat((t0[keep] + phase[keep] * step).astype(np.float32), n)
    ft = np.float32 if start.size < 1 << 24 else np.float64  # float32 counts are exact below 2**24
    k = np.arange(start.size, dtype=ft)
    k -= np.repeat((np.cumsum(n) - n).astype(ft), n)
    t = np.multiply(k, ft(step), out=k)
    t += start
    # per axis in voxel units: (c - lower) / voxel + t * u / voxel, in float32
    a = (c - lo) / grid.voxel
    b = u[keep] / grid.voxel
    flat = None
    for axis, size in enumerate((nx, ny, nz)):
        f = np.repeat(b[:, axis].astype(np.float32), n)
        f *= t
        f += np.float32(a[axis])
        i = np.empty(f.size, np.int32)
        np.floor(f, out=i, casting="unsafe")  # 8x faster than f.astype(np.int32)
        np.clip(i, 0, size - 1, out=i)  # slab ends may round onto a face
        if flat is None:
            flat = i
        else:
            flat *= size
            flat += i
    free[flat] = True
    return free.reshape(nx, ny, nz)
