"""What the LiDAR rays of one scan say about space: per-voxel ray labels, and UnO-style ray samples.

Voxel ray labels (:func:`ray_voxel_labels`, stored in the cache as ``ray_labels``): a voxel
holding a LiDAR return is occupied (:data:`RAY_OCC`), a voxel a ray crossed before its return
is free (:data:`RAY_FREE`, the observed-free walk of
:func:`rolls_core.labels.semantic.observed_free`), everything else is unknown
(:data:`RAY_UNKNOWN`). Occupied wins over free: a ray grazing a voxel that holds another return
does not clear it.

UnO-style ray samples (:func:`ray_samples`, the ``uno_l`` / ``uno_r`` baselines):

UnO (Agro et al., CVPR 2024) supervises an occupancy field with points sampled along LiDAR
rays: space between the sensor and a return is free, a thin layer just behind the return is
occupied. For a LiDAR point p seen from the sensor at c, with d = |p - c| and u = (p - c) / d:

* free samples     c + t u,  t ~ U(min_range, d - free_margin),  label 0 (uniform on the ray
  up to a margin before the return: UnO's negatives);
* occupied samples c + t u,  t ~ d + U(0, 1] * occupied_depth,  label 1 (within
  ``occupied_depth`` behind the return: UnO's positives).

Unlike the ALSO-style occupancy queries (:mod:`.queries`: a symmetric +-0.1 m shell around
the surface plus far-empty samples), the free samples cover the whole ray evenly and the
occupied layer is thicker. All in the grid frame, metres; a pure function of its arguments.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import RollsError
from ..grid import GridSpec
from .queries import _keep_in_grid
from .semantic import observed_free

RAY_FREE = 0  # ray_labels: a LiDAR ray crossed the voxel before its return
RAY_OCC = 1  # ray_labels: the voxel holds a LiDAR return
RAY_UNKNOWN = 255  # ray_labels: no ray observed the voxel


def ground_flags(points: np.ndarray, grid: GridSpec, classes: np.ndarray | None = None,
                 ground_z: np.ndarray | float | None = None) -> np.ndarray | None:
    """``[N]`` bool: which returns lie on the ground, for the ground handling of
    :func:`~rolls_core.labels.semantic.observed_free`. From the per-point rolls ``classes``
    (1 = ground) when given; else the returns within half a voxel height of ``ground_z`` (grid
    z, one value or ``[N]``: e.g. the ground under each return's column) when given, or on a
    ground-aligned grid of z = 0; else None (a legacy sensor-frame grid does not know where the
    ground is)."""
    if classes is not None:
        return np.asarray(classes).reshape(-1) == 1
    if ground_z is None and not grid.ground_aligned:
        return None
    ground = grid.height_origin if ground_z is None else ground_z
    return np.abs(np.asarray(points)[:, 2] - ground) < grid.voxel[2] / 2


def ray_voxel_labels(points: np.ndarray, origin: np.ndarray, grid: GridSpec, rng: np.random.Generator,
                     max_rays: int = 16384, free_margin: float = 0.4, ground: np.ndarray | None = None,
                     min_range: float = 0.5) -> np.ndarray:
    """``[X, Y, Z]`` uint8 ray labels of one LiDAR scan (module docstring).

    Args:
        points: ``[N, >=3]`` LiDAR returns, grid frame (m).
        origin: ``[3]`` LiDAR position, grid frame (m).
        grid: the voxel grid.
        rng: picks the ``max_rays`` rays walked for free space (every return marks its voxel).
        max_rays, free_margin, ground: as :func:`~rolls_core.labels.semantic.observed_free`
            (``ground [N]`` bool, e.g. :func:`ground_flags`).
        min_range: returns closer than this to the origin (m) are neither occupied nor rays
            (ego-vehicle returns).

    Returns:
        :data:`RAY_OCC` where a return lies, :data:`RAY_FREE` where a ray passed before its
        return, :data:`RAY_UNKNOWN` elsewhere.
    """
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] < 3:
        raise RollsError(f"ray_voxel_labels: points must be [N, >=3], got shape {p.shape}")
    c = np.asarray(origin, np.float64).reshape(3)
    d2 = ((p[:, :3].astype(np.float64) - c) ** 2).sum(1)
    keep = d2 > min_range ** 2
    p = p[keep, :3]
    g = None if ground is None else np.asarray(ground, bool).reshape(-1)[keep]
    labels = np.where(observed_free(p, c, grid, rng, max_rays, free_margin, ground=g), RAY_FREE, RAY_UNKNOWN
                      ).astype(np.uint8)
    hit = p[grid.in_bounds(p)]
    ijk = np.minimum(grid.point_to_index(hit), np.array(grid.shape) - 1)  # a return on the upper face
    labels[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = RAY_OCC  # after the free walk: occupied wins
    return labels


@dataclass
class RayConfig:
    """How many ray samples per frame, and where.

    Attributes:
        num_samples: S, samples per frame (both kinds together; fixed so batches stack).
        occupied_fraction: share of occupied samples (0.5 balances the BCE).
        occupied_depth: eps (m): occupied samples lie in (d, d + eps] behind the return.
        free_margin: free samples end this far (m) before the return (range noise).
        min_range: rays of points closer than this (m) are not used (ego returns); free
            samples start here.
    """

    num_samples: int = 8192
    occupied_fraction: float = 0.5
    occupied_depth: float = 0.3
    free_margin: float = 0.1
    min_range: float = 0.5

    def validate(self) -> None:
        if self.num_samples < 1:
            raise RollsError(f"rays.num_samples must be >= 1, got {self.num_samples}")
        if not 0.0 <= self.occupied_fraction <= 1.0:
            raise RollsError(f"rays.occupied_fraction must be in [0, 1], got {self.occupied_fraction}")
        if not self.occupied_depth > 0 or self.free_margin < 0 or self.min_range < 0:
            raise RollsError("rays: occupied_depth must be > 0 m, free_margin and min_range >= 0 m")


def ray_samples(points: np.ndarray, origin: np.ndarray, rng: np.random.Generator,
                cfg: RayConfig | None = None, grid: GridSpec | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Free and occupied samples along the rays of one LiDAR scan (module docstring).

    Args:
        points: ``[N, >=3]`` LiDAR returns, grid frame (m); those inside ``grid`` and beyond
            ``min_range + free_margin`` from the origin are used.
        origin: ``[3]`` LiDAR position c, grid frame (m).
        rng: the only source of randomness.
        cfg: counts and distances (default :class:`RayConfig`).
        grid: samples outside it are redrawn (default :class:`GridSpec`).

    Returns:
        ``samples [S, 3]`` float32 and ``labels [S]`` float32 (1 occupied, 0 free), occupied
        first. ``RollsError`` when no usable return exists.
    """
    cfg = cfg or RayConfig()
    grid = grid or GridSpec()
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise RollsError(f"ray_samples: points must be [N, >=3], got shape {pts.shape}")
    c = np.asarray(origin, dtype=np.float64).reshape(3)
    p = pts[grid.in_bounds(pts), :3].astype(np.float64)
    d = np.linalg.norm(p - c, axis=1)
    keep = d > cfg.min_range + cfg.free_margin
    p, d = p[keep], d[keep]
    if p.shape[0] == 0:
        raise RollsError("ray_samples: no LiDAR return inside the grid beyond min_range")
    n_occ = int(round(cfg.num_samples * cfg.occupied_fraction))
    n_free = cfg.num_samples - n_occ
    over = 1.25  # samples pushed out of the grid are dropped and redrawn from the rest

    def rays(n: int) -> tuple[np.ndarray, np.ndarray]:
        i = rng.integers(0, p.shape[0], size=max(int(np.ceil(n * over)), 1))
        return (p[i] - c) / d[i, None], d[i]

    u, di = rays(n_occ)
    t = di + cfg.occupied_depth * (1.0 - rng.random(di.shape[0]))  # (d, d + eps]
    occ = _keep_in_grid(c + t[:, None] * u, grid, n_occ, rng)
    if occ.shape[0] < n_occ:  # every layer left the grid (returns on its far faces): use the returns
        occ = _keep_in_grid(c + di[:, None] * u, grid, n_occ, rng)
    u, di = rays(n_free)
    t = cfg.min_range + rng.random(di.shape[0]) * (di - cfg.free_margin - cfg.min_range)  # [min_range, d - margin)
    free = _keep_in_grid(c + t[:, None] * u, grid, n_free, rng)
    samples = np.concatenate([occ, free]).astype(np.float32)
    if samples.shape[0] != cfg.num_samples:
        raise RollsError(f"ray_samples: could only place {samples.shape[0]} of {cfg.num_samples} samples "
                         "inside the grid (is the sensor origin far outside it?)")
    labels = np.concatenate([np.ones(occ.shape[0], np.float32), np.zeros(free.shape[0], np.float32)])
    return samples, labels
