"""GridSpec: the one source of truth for the occupancy grid's geometry.

Frame: ``frame_id``, metric units, x forward, y left, z up (REP 103). By default a ground-aligned
base frame (``base_footprint``, REP 105): z = 0 is the ground under the robot, so heights are metres
above the ground on any robot. A ``ground_aligned=False`` grid is the legacy sensor frame of older
checkpoints (the training LiDAR's frame, z = 0 at the LiDAR). Index ``(i, j, k)`` addresses the voxel whose
lower corner is ``(x_min + i*vx, y_min + j*vy, z_min + k*vz)``. Arrays over the grid are laid
out ``[X, Y, Z]`` (3D) and ``[X, Y]`` (BEV); every shape in the project comes from here.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .errors import RollsError

# REP 105's ground-aligned base frame: the default grid frame, and the frame in which a radar's
# mounting pose and a legacy grid's pose are given
BASE_FRAME = "base_footprint"


def layers_overlapping(z_lower: float, voxel_z: float, Z: int, lo: float, hi: float) -> np.ndarray:
    """``[Z]`` bool: the layers of a grid starting at ``z_lower`` (m, ``voxel_z`` high) whose voxel
    overlaps ``[lo, hi)``: the published grid's obstacle band over a flat ground."""
    z0 = z_lower + np.arange(Z) * voxel_z  # voxel bottoms
    return (z0 + voxel_z > lo) & (z0 < hi)


def _pair(v: Sequence[float], name: str) -> tuple[float, float]:
    try:
        lo, hi = float(v[0]), float(v[1])
    except (TypeError, ValueError, IndexError) as exc:
        raise RollsError(f"grid: {name} must be [min, max], got {v!r}") from exc
    if not (np.isfinite(lo) and np.isfinite(hi)) or hi <= lo:
        raise RollsError(f"grid: {name} must be finite with min < max, got {v!r}")
    return lo, hi


@dataclass(frozen=True)
class GridSpec:
    """Axis-aligned voxel grid.

    Attributes:
        x_range, y_range, z_range: ``(min, max)`` bounds in metres, max exclusive.
        voxel_size: edge length in metres, one value or ``(vx, vy, vz)``.
        frame_id: the frame the grid lives in.
        ground_aligned: True when z = 0 of ``frame_id`` is the ground under the robot (a REP 105
            base frame); False for the legacy sensor frame (heights above the grid floor).

    The default, x [0, 51.2) y [-25.6, 25.6) z [-0.2, 5.8) at 0.4 m (128 x 128 x 15), covers what
    a forward radar sees, up to 5.8 m above the ground. The ground (z = 0) lies in the middle of
    the lowest layer [-0.2, 0.2), not on a layer boundary: road hits fall into that one layer, and
    the obstacle band (0.25 m and up) starts at the next one, so the road is never in the band.
    """

    x_range: tuple[float, float] = (0.0, 51.2)
    y_range: tuple[float, float] = (-25.6, 25.6)
    z_range: tuple[float, float] = (-0.2, 5.8)
    voxel_size: float | tuple[float, float, float] = 0.4
    frame_id: str = BASE_FRAME
    ground_aligned: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "x_range", _pair(self.x_range, "x_range"))
        object.__setattr__(self, "y_range", _pair(self.y_range, "y_range"))
        object.__setattr__(self, "z_range", _pair(self.z_range, "z_range"))
        vs = self.voxel_size
        if np.isscalar(vs):
            vs = (vs, vs, vs)
        try:
            vs = tuple(float(v) for v in vs)
        except (TypeError, ValueError) as exc:
            raise RollsError(f"grid: voxel_size must be a number or 3 numbers, got {self.voxel_size!r}") from exc
        if len(vs) != 3 or not all(np.isfinite(v) and v > 0 for v in vs):
            raise RollsError(f"grid: voxel_size must be positive, got {self.voxel_size!r}")
        object.__setattr__(self, "voxel_size", vs)
        if not isinstance(self.frame_id, str) or not self.frame_id:
            raise RollsError(f"grid: frame_id must be a non-empty string, got {self.frame_id!r}")
        if not isinstance(self.ground_aligned, (bool, np.bool_)):
            raise RollsError(f"grid: ground_aligned must be true or false, got {self.ground_aligned!r}")
        object.__setattr__(self, "ground_aligned", bool(self.ground_aligned))
        for name, (lo, hi), v in zip("xyz", self.ranges, vs):
            n = (hi - lo) / v
            if abs(n - round(n)) > 1e-6 * max(1.0, n):
                raise RollsError(f"grid: {name} extent {hi - lo:g} m is not a whole number of {v:g} m voxels")

    # ---- shapes -------------------------------------------------------------------------
    @property
    def ranges(self) -> tuple[tuple[float, float], ...]:
        return (self.x_range, self.y_range, self.z_range)

    @property
    def voxel(self) -> np.ndarray:
        """``[3]`` float64 voxel edge lengths (vx, vy, vz) in metres."""
        return np.asarray(self.voxel_size, dtype=np.float64)

    @property
    def lower(self) -> np.ndarray:
        """``[3]`` float64 lower corner of the grid (x_min, y_min, z_min)."""
        return np.array([r[0] for r in self.ranges], dtype=np.float64)

    @property
    def upper(self) -> np.ndarray:
        """``[3]`` float64 upper corner (exclusive)."""
        return np.array([r[1] for r in self.ranges], dtype=np.float64)

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(X, Y, Z)`` voxel counts; the paper default is (128, 128, 15)."""
        return tuple(int(round((hi - lo) / v)) for (lo, hi), v in zip(self.ranges, self.voxel_size))

    @property
    def bev_shape(self) -> tuple[int, int]:
        """``(X, Y)`` cell counts of the bird's-eye-view plane."""
        return self.shape[:2]

    @property
    def height_origin(self) -> float:
        """The z (metres, grid frame) that height maps and height heads measure from: 0.0 (the
        ground) for a ground-aligned grid, else ``z_range[0]`` (the legacy grid's floor)."""
        return 0.0 if self.ground_aligned else self.z_range[0]

    @property
    def frame_description(self) -> str:
        """One line naming the frame, e.g. ``base_footprint (ground-aligned: z = 0 on the ground)``."""
        if self.ground_aligned:
            return f"{self.frame_id} (ground-aligned: z = 0 on the ground)"
        return f"{self.frame_id} (legacy sensor frame: z = 0 at the sensor, heights above the grid floor)"

    @property
    def num_voxels(self) -> int:
        x, y, z = self.shape
        return x * y * z

    # ---- metric <-> index ---------------------------------------------------------------
    def in_bounds(self, points: np.ndarray) -> np.ndarray:
        """``[N]`` bool: the xyz of ``points [N, >=3]`` lies inside the grid (max exclusive).

        Column by column in the points' own float dtype (no [N, 3] temporaries or upcast: 6x
        faster on a 128-beam float32 scan), with the bounds rounded so that the answer is the
        one exact arithmetic gives."""
        p = np.asarray(points)
        if p.shape[0] == 0:
            return np.zeros(0, dtype=bool)
        dt = p.dtype if p.dtype.kind == "f" else np.dtype(np.float64)
        m = np.ones(p.shape[0], dtype=bool)
        for axis, (lo, hi) in enumerate(self.ranges):
            c = p[:, axis]
            # a bound rounded in a narrower dtype must not move a point across the edge
            lo_c, hi_c = dt.type(lo), dt.type(hi)
            if float(lo_c) < lo:
                lo_c = np.nextafter(lo_c, dt.type(np.inf))
            if float(hi_c) < hi:  # no value of dt lies in (hi_c, hi): x < hi <=> x <= hi_c
                m &= c <= hi_c
            else:
                m &= c < hi_c
            m &= c >= lo_c
        return m

    def point_to_index(self, points: np.ndarray) -> np.ndarray:
        """``[N, 3]`` int64 voxel index of each point's xyz (unclipped; check ``in_bounds``)."""
        p = np.asarray(points, dtype=np.float64)[:, :3]
        return np.floor((p - self.lower) / self.voxel).astype(np.int64)

    def point_to_cell(self, points: np.ndarray) -> np.ndarray:
        """``[N, 2]`` int64 BEV cell index (i, j) of each point's xy."""
        return self.point_to_index(points)[:, :2]

    def index_to_center(self, index: np.ndarray) -> np.ndarray:
        """``[N, 3]`` float64 metric centre of voxels ``index [N, 3]``."""
        return self.lower + (np.asarray(index, dtype=np.float64) + 0.5) * self.voxel

    def cell_to_center(self, cell: np.ndarray) -> np.ndarray:
        """``[N, 2]`` float64 metric xy centre of BEV cells ``cell [N, 2]``."""
        return self.lower[:2] + (np.asarray(cell, dtype=np.float64) + 0.5) * self.voxel[:2]

    def voxel_centers(self) -> np.ndarray:
        """``[X, Y, Z, 3]`` float32 metric centres of every voxel."""
        axes = [lo + (np.arange(n) + 0.5) * v for (lo, _), n, v in zip(self.ranges, self.shape, self.voxel_size)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).astype(np.float32)

    def axis_centers(self, axis: int) -> np.ndarray:
        """``[n]`` float64 centres of the voxels along ``axis`` (0 = x, 1 = y, 2 = z)."""
        lo, _ = self.ranges[axis]
        return lo + (np.arange(self.shape[axis]) + 0.5) * self.voxel_size[axis]

    def layers_overlapping(self, lo: float, hi: float) -> np.ndarray:
        """``[Z]`` bool: the layers whose voxel overlaps grid z ``[lo, hi)`` (:func:`layers_overlapping`)."""
        return layers_overlapping(self.z_range[0], self.voxel_size[2], self.shape[2], lo, hi)

    def normalize(self, points: np.ndarray) -> np.ndarray:
        """``[N, 3]`` xyz mapped to [-1, 1] per axis (the ``align_corners=False`` convention of
        ``torch.nn.functional.grid_sample``): -1 is the lower grid edge, +1 the upper."""
        p = np.asarray(points, dtype=np.float64)[:, :3]
        return (2.0 * (p - self.lower) / (self.upper - self.lower) - 1.0).astype(np.float32)

    # ---- (de)serialisation --------------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "x_range": list(self.x_range),
            "y_range": list(self.y_range),
            "z_range": list(self.z_range),
            "voxel_size": list(self.voxel_size),
            "frame_id": self.frame_id,
            "ground_aligned": self.ground_aligned,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "GridSpec":
        """The grid of a record; one without ``ground_aligned`` (older checkpoints and caches) is
        the legacy sensor frame, its missing keys taking the legacy defaults (:data:`LEGACY_GRID`)."""
        if not isinstance(d, dict):
            raise RollsError(f"grid: expected a mapping, got {type(d).__name__}")
        unknown = set(d) - {"x_range", "y_range", "z_range", "voxel_size", "frame_id", "ground_aligned"}
        if unknown:
            raise RollsError(f"grid: unknown keys {sorted(unknown)}")
        if "ground_aligned" not in d:
            d = {**LEGACY_GRID, **d}
        return cls(**d)


# The grid of records written before grids were ground-aligned: the training LiDAR's frame.
LEGACY_GRID = {"z_range": (-3.0, 3.0), "frame_id": "lidar", "ground_aligned": False}
