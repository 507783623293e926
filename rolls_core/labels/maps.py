"""BEV label maps over the grid: the LiDAR height map and the radar mask (the paper's M)."""
from __future__ import annotations

import numpy as np

from ..grid import GridSpec


def _cells(points: np.ndarray, grid: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    """Flat BEV cell index ``i * Y + j`` and z of the points inside the grid (3D bounds)."""
    p = np.asarray(points)
    p = p[grid.in_bounds(p)]
    nx, ny = grid.bev_shape
    (x0, y0, _), (vx, vy, _) = grid.lower, grid.voxel
    # inside the grid the offsets are >= 0, so truncation is floor; float rounding at the upper
    # edge can give index X or Y for a point just inside, hence the clamp
    i = np.minimum(((p[:, 0] - x0) / vx).astype(np.int64), nx - 1)
    j = np.minimum(((p[:, 1] - y0) / vy).astype(np.int64), ny - 1)
    return i * ny + j, p[:, 2]


def height_map(points: np.ndarray, grid: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    """LiDAR height map: max z per xy cell, as height above ``grid.height_origin`` (the ground of a
    ground-aligned grid; the floor ``z_min`` of a legacy sensor-frame grid).

    Args:
        points: ``[N, >=3]`` grid frame (m); points outside the grid's 3D bounds are ignored.
        grid: the grid.

    Returns:
        ``height [X, Y]`` float32 ``max z - height_origin`` (m, clamped >= 0: a cell whose top lies
        in the layer below the ground reads 0; 0 where invalid) and
        ``valid [X, Y]`` bool (the cell holds at least one point).
    """
    flat, z = _cells(points, grid)
    nx, ny = grid.bev_shape
    top = np.full(nx * ny, -np.inf, dtype=np.float64)
    np.maximum.at(top, flat, z.astype(np.float64))
    valid = np.isfinite(top)
    height = np.where(valid, np.maximum(top - grid.height_origin, 0.0), 0.0).astype(np.float32)
    return height.reshape(nx, ny), valid.reshape(nx, ny)


def radar_mask(points: np.ndarray, grid: GridSpec) -> np.ndarray:
    """``[X, Y]`` bool: the cell holds at least one radar point (grid frame, 3D bounds)."""
    flat, _ = _cells(points, grid)
    nx, ny = grid.bev_shape
    mask = np.zeros(nx * ny, dtype=bool)
    mask[flat] = True
    return mask.reshape(nx, ny)
