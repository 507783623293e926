"""Per-frame labelling: one paired scan -> the fields of one cache frame (``label_frame``), and the
frame's ground truth (``frame_ground_truth``: the simulator's GT topic, else the LiDAR's own
per-point labels). The one code path of ``rolls labels`` and ``rolls eval``; pure functions of
(points, sensor origin, config, rng), with no bag reading and no cache writing.
"""
from __future__ import annotations

import zlib
from typing import TYPE_CHECKING

import numpy as np

from ..grid import GridSpec
from .maps import height_map, radar_mask
from .queries import occupancy_queries
from .rays import ground_flags, ray_voxel_labels
from .semantic import MAX_CLASS, UNKNOWN, lidar_label_gt_points, observed_free

if TYPE_CHECKING:  # the config imports the label settings of this package: annotation only
    from ..data.config import LabelsConfig
FLOAT16_MAX = float(np.finfo(np.float16).max)
GROUND = 1  # DESIGN.md section 4 class ids: 0 unlabeled, 1 ground, 2.. objects


def occupancy_gt(gt_points: np.ndarray, grid: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    """Simulator ground truth -> ``occ_gt [X, Y, Z]`` and ``bev_labels [X, Y]`` (uint8 class ids).

    ``gt_points [N, 4]``: occupied voxel centres x y z (grid frame) and their class label.
    In ``occ_gt`` 0 means free, so an occupied voxel labelled 0 (unlabeled) is stored as 255;
    labels above 253 are clipped to 253 (254 is reserved for unknown, :func:`lidar_occupancy_gt`).
    BEV rule: the class of the highest occupied non-ground voxel of the column; a column with
    only ground is ground (1); an empty column is 0. (Poles and vehicles beat the road under them.)
    """
    nx, ny, nz = grid.shape
    occ = np.zeros((nx, ny, nz), np.uint8)
    bev = np.zeros((nx, ny), np.uint8)
    p = np.asarray(gt_points, dtype=np.float64)
    if p.size == 0:
        return occ, bev
    inside = grid.in_bounds(p)
    idx = grid.point_to_index(p[inside])
    idx = np.minimum(idx, np.array([nx - 1, ny - 1, nz - 1]))
    lab = p[inside, 3].astype(np.int64)
    lab = np.where(lab <= 0, 255, np.minimum(lab, MAX_CLASS)).astype(np.uint8)
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = lab
    flat = idx[:, 0] * ny + idx[:, 1]
    bev_flat = bev.reshape(-1)
    bev_flat[flat[lab == GROUND]] = GROUND
    top = np.full(nx * ny, -1, np.int64)
    obj = lab != GROUND
    np.maximum.at(top, flat[obj], idx[obj, 2])  # highest non-ground voxel per column
    cols = np.flatnonzero(top >= 0)
    bev_flat[cols] = occ.reshape(nx * ny, nz)[cols, top[cols]]
    return occ, bev


def lidar_occupancy_gt(lidar: np.ndarray, classes: np.ndarray, origin: np.ndarray, grid: GridSpec,
                       rng: np.random.Generator, max_rays: int = 16384, free_margin: float = 0.4
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Labelled LiDAR -> ``occ_gt [X, Y, Z]`` / ``bev_labels [X, Y]`` uint8 that know what they do not know.

    ``lidar [N, >=3]`` points (grid frame, m) with ``classes [N]`` rolls ids, seen from
    ``origin [3]``. Observed occupied: the hit voxels, class by the per-voxel vote
    (:func:`..labels.semantic.lidar_label_gt_points`) and the simulator's rules
    (:func:`occupancy_gt`: 255 for an occupied voxel with only unlabeled points). Observed free
    (0): voxels that up to ``max_rays`` rays passed through before their return
    (:func:`..labels.semantic.observed_free`; rays onto ground stop a voxel height above it).
    Everything else is :data:`UNKNOWN` (254).
    BEV: columns with a hit follow :func:`occupancy_gt`; a column without a hit is unknown
    even when rays crossed it (its ground may just lie between two beams; docs/readme/data.md).
    """
    occ, bev = occupancy_gt(lidar_label_gt_points(lidar, classes, grid), grid)
    free = observed_free(lidar, origin, grid, rng, max_rays, free_margin, ground=np.asarray(classes) == GROUND)
    occ[(occ == 0) & ~free] = UNKNOWN
    hit = (occ != 0) & (occ != UNKNOWN)
    bev[~hit.any(axis=2)] = UNKNOWN
    return occ, bev


def frame_ground_truth(lidar: np.ndarray, origin: np.ndarray, cfg: LabelsConfig, rng: np.random.Generator,
                       gt_points: np.ndarray | None = None, lidar_labels: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray, str] | None:
    """``(occ_gt, bev_labels, source)`` of one frame, or None: the GT topic's voxels when given
    (``source`` ``gt_topic``), else the LiDAR's own labels (``lidar_labels``, via
    :func:`lidar_occupancy_gt` with ``data.label_rays`` / ``data.label_free_margin``).
    The one code path of ``rolls labels`` and ``rolls eval``."""
    if gt_points is not None:
        return (*occupancy_gt(gt_points, cfg.grid), "gt_topic")
    if lidar_labels is not None:
        return (*lidar_occupancy_gt(lidar, lidar_labels, origin, cfg.grid, rng, cfg.data.label_rays,
                                    cfg.data.label_free_margin), "lidar_labels")
    return None


def label_frame(radar: np.ndarray, lidar: np.ndarray, origin: np.ndarray, cfg: LabelsConfig,
                rng: np.random.Generator, frame_id: str, stamps: tuple[int, int] = (0, 0),
                gt_points: np.ndarray | None = None, lidar_labels: np.ndarray | None = None,
                gt_rng: np.random.Generator | None = None) -> dict:
    """One paired scan -> the cache fields of one frame (see :mod:`.shards`).

    Args:
        radar: ``[P, 5]`` radar points already in the grid frame.
        lidar: ``[N, 5]`` LiDAR points (x y z intensity 0), grid frame.
        origin: ``[3]`` LiDAR sensor position, grid frame (``PairedScan.lidar_origin``: its mount in
            the base frame; zeros for a legacy LiDAR-frame grid).
        rng: the frame's randomness (query sampling, subsampling).
        gt_points: ``[M, 4]`` simulator ground truth voxel centres + label, or None.
        lidar_labels: ``[N]`` uint8 rolls classes of ``lidar``'s rows, or None; used for the
            ground truth when ``gt_points`` is None (:func:`frame_ground_truth`).
        gt_rng: randomness of the ground truth's ray subset (default ``rng``);
            :func:`frame_rng` ``stream=1`` lets ``rolls eval`` draw the same rays.
    ``frame["ray_labels"]``: the scan's voxel ray labels (:func:`.rays.ray_voxel_labels`, with
    ``data.label_rays`` rays and ``data.label_free_margin``; ground from ``lidar_labels``, else
    from the height on a ground-aligned grid). Sets ``frame["gt_source"]`` (not stored in the
    cache) when there is ground truth.
    """
    grid = cfg.grid
    radar = np.asarray(radar, np.float32)
    lidar = np.asarray(lidar, np.float32)
    lidar_in = lidar[grid.in_bounds(lidar)]
    queries, labels = occupancy_queries(lidar_in, origin, rng, cfg.queries, grid)
    hmap, hvalid = height_map(lidar_in, grid)
    radar_in = radar[grid.in_bounds(radar)]
    keep = cfg.cache.lidar_max_points
    if keep and lidar_in.shape[0] > keep:
        lidar_in = lidar_in[np.sort(rng.choice(lidar_in.shape[0], keep, replace=False))]
    if cfg.cache.lidar_dtype == "float16":
        if lidar_in.size and np.abs(lidar_in[:, 3]).max() > FLOAT16_MAX:  # e.g. uint16 reflectivity
            lidar_in = lidar_in.copy()
            np.clip(lidar_in[:, 3], -FLOAT16_MAX, FLOAT16_MAX, out=lidar_in[:, 3])
        lidar_in = lidar_in.astype(np.float16)
    frame = {
        "frame_id": frame_id, "radar": radar_in, "lidar": lidar_in, "queries": queries,
        "query_labels": labels.astype(np.uint8), "height_map": hmap, "height_valid": hvalid,
        "radar_mask": radar_mask(radar_in, grid), "lidar_origin": np.asarray(origin, np.float32).reshape(3),
        "stamps": np.asarray(stamps, np.int64),
    }
    gt = frame_ground_truth(lidar, origin, cfg, rng if gt_rng is None else gt_rng, gt_points, lidar_labels)
    if gt is not None:
        frame["occ_gt"], frame["bev_labels"], frame["gt_source"] = gt
    # every return, also those outside the grid: their rays still cross it
    frame["ray_labels"] = ray_voxel_labels(lidar, origin, grid, rng, cfg.data.label_rays, cfg.data.label_free_margin,
                                           ground_flags(lidar, grid, lidar_labels), cfg.queries.min_range)
    return frame


def frame_rng(seed: int, stem: str, index: int, stream: int = 0) -> np.random.Generator:
    """Deterministic per-frame generator: same (seed, bag, radar index) -> same queries.
    ``stream`` > 0 gives independent generators of the same frame (1: the ground truth's rays)."""
    return np.random.default_rng([seed, zlib.crc32(stem.encode()), index] + ([stream] if stream else []))
