"""Predictor: radar points -> OccupancyResult, the one inference path (node, replay, eval).

Fast mode computes the dense occupancy over all X*Y*Z voxels without sampling: the occupancy
head's first layer distributes over the fused plane features (see
:mod:`rolls_core.model.heads`), so it is applied once per plane pixel (a 1x1 conv on each
plane) and the per-voxel pre-activation is the broadcast sum
``P_bev[x, y] + P_fv[y, z] + P_sv[x, z]``; only ReLU and the remaining (small) layers run
per voxel, in X-slabs that stay in cache, into buffers allocated once. BatchNorm is folded
into the convolutions. The naive mode is the straightforward reference: bilinear sampling of
the three planes at every voxel centre and the full MLP per voxel, through the same weights.

Frames: :meth:`Predictor.set_radar_pose` takes the radar's mounting pose in the robot's
ground-aligned base frame (REP 105 ``base_footprint``: z = 0 on the ground, the numbers of a URDF).
For a ground-aligned grid that frame is the grid frame. For a legacy sensor-frame grid
(``GridSpec.ground_aligned`` False: older checkpoints, the training LiDAR's frame) the pose is
converted into the grid frame with the pose of the grid frame in the base frame: the checkpoint's
``inference["grid_in_base"]`` record (``{"xyz": [3] m, "rpy": [3] rad}``), else the ``grid_in_base``
argument (the node's ``legacy.grid_in_base.*``); with neither, the pose is refused. A mounting
that puts the radar on or below the ground, or outside the grid, is refused (``RollsError``).

The obstacle grid (int8 0..100, -1 unknown) is the maximum occupancy probability over a band
of z per BEV cell, -1 outside the radar's field of view and range and in its shadow (below).
The band is given in metres either relative to the ground (``reference: ground``, default) or in grid-frame z
(``reference: grid``). A voxel belongs to the band when its z interval overlaps the band.
The ground is the mounting ground (:attr:`Predictor.mount_ground_z`, grid-frame z: 0 for a
ground-aligned grid; for a legacy grid the base frame's z = 0 plane in the grid frame at the
radar's xy; or an explicit ``ground_z``). With ``ground_estimate`` on (``auto``: on for legacy
grids only) the frame's own estimate replaces it when within ``max_ground_deviation_m``. The
per-frame estimate is the median, over
visible columns, of the top face of each column's lowest run of voxels with p >= ``occupied``
(a flat-ground assumption). A visible cell holding a radar return at obstacle height (the
return's z inside the band) is published at least ``return_floor`` (default 65, Nav2's
occupied threshold: a return at obstacle height is an obstacle; 25..64 would only keep it from
being free). Measured on held-out simulated worlds (3 scans each, K = 5), 65 against 50 raised
the grid's obstacle F1 from 0.38 to 0.41 (default radar), 0.19 to 0.20 (TI-like) and 0.41 to 0.49
(ZF-like), the multipath ghosts and clutter the simulator makes included; free recall and the
obstacles published free do not change (a return was never free). A mounting whose band misses
the grid's z range is refused (``RollsError``).

The shadow (``occlusion: unknown``, default): a cell that would be published free (below
``FREE_BELOW``) but lies behind a published obstacle (at least ``OCCUPIED_FROM``, with at least
``SHADOW_MIN_NEIGHBOURS`` obstacle neighbours: a surface, not a lone return), on the ray from the
radar, is published -1: the radar did not see it, and the value there is the model's prior for
what the evaluation LiDAR, mounted higher, saw behind cars and walls (:class:`RadarShadow`). A
shadowed cell below ``occlusion_keep_free`` (8: p < 0.08) stays free, where the model is sure
without a line of sight; obstacles and undecided cells (25..64) keep their values. Measured on
the held-out simulated worlds (docs/readme/model.md, "The shadow"), with the bundled model, the
obstacles published free fall from 0.24 to 0.14 and the free cells published free from 0.88 to
0.75. ``occlusion: off`` publishes the model's value everywhere in the field of view.

A full detection list (:func:`rolls_core.sensors.saturated_reach`, the ``reach_m`` of
:meth:`Predictor.predict`): a radar that reports at most N detections keeps the strongest, so
when a scan holds N, its silence far out says nothing. Beyond the reach of a weak obstacle at the
scan's weakest kept power, a cell that would be published free is -1. Obstacles and undecided
cells keep their values.

The height map (grid z, m) is, by default (``height_source: occupancy``), the centre of each
column's highest voxel with p >= 0.5, and the ground where no voxel is: on held-out simulated
worlds that is closer to the evaluation LiDAR's highest return (``height_mae`` 0.36 m) than the
model's height head (0.52 m) and than a flat ground (0.53 m) (docs/readme/eval.md). The head
(``height_source: head``) stays part of the model: the paper's height supervision trains the
TPV planes through it.

Precision (``precision``): ``fp32`` runs everything in float32 (the fast/naive contract: the
same probabilities within 1e-5). ``bf16`` runs the BEV plane's backbone (the 2D U-Net over
X x Y: 239 M of the three backbones' 300 M multiply-adds) in bfloat16, channels-last, its output back in
float32; the rest (encoder, the thin FV / SV backbones, whose bfloat16 runs were no faster and
less exact, the occupancy head, calibration) stays float32. On a CPU with native bfloat16 units
(AMX or AVX512-BF16) that backbone runs about 3x faster; elsewhere bfloat16 is emulated and
slower. ``auto`` is ``bf16`` where the CPU reports those units (:func:`native_bf16`) and ``fp32``
elsewhere. The published values move by a few points (docs/readme/node.md: how many cells
change Nav2 class).

A checkpoint with a ``bev_seg`` head (:mod:`rolls_core.model.downstream`) also yields
``bev_seg``: the fast loop copies each slab's occupancy features (its first hidden layer, after
the ReLU) of the head's columns into one buffer, pooled over z once per frame, then the head's
U-Net; the naive mode samples those features at every voxel centre instead.
"""
from __future__ import annotations

import copy
import ctypes
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from msg_adapters import DEFAULT_LIMITS

from .checkpoint import Checkpoint, load
from .config import from_dict
from .errors import RollsError
from .export import BACKENDS
from .frames import DEFAULT_RADAR_MOUNT, GROUND_ESTIMATES, OCCLUSIONS, grid_pose_in_base, ground_plane_z
from .geometry import from_xyz_rpy, invert, rpy_to_matrix, to_xyz_rpy
from .grid import GridSpec

MODES = ("fast", "naive")
PRECISIONS = ("fp32", "bf16", "auto")


def native_bf16() -> bool:
    """Whether this CPU has native bfloat16 matrix units (the ``amx_bf16`` or ``avx512_bf16``
    flags of /proc/cpuinfo; False where that file is absent or unreadable)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[-1].split())
                    return bool(flags & {"amx_bf16", "avx512_bf16"})
    except OSError:
        pass
    return False


class _Bf16Backbone(nn.Module):
    """A plane backbone run in bfloat16 (channels-last), taking and returning float32 (a copy:
    the model's own float32 backbone is left as it is)."""

    def __init__(self, backbone: nn.Module):
        super().__init__()
        self.inner = copy.deepcopy(backbone).to(torch.bfloat16).to(memory_format=torch.channels_last)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.inner(x.to(torch.bfloat16).contiguous(memory_format=torch.channels_last)).float()


# where the published height map comes from (module docstring)
HEIGHT_SOURCES = ("occupancy", "head")
# Nav2's default free threshold (free_thresh 0.25) on the 0..100 grid: below this a cell is free
FREE_BELOW = 25
# Nav2's default occupied threshold (occupied_thresh 0.65): from this value up a cell is an obstacle
OCCUPIED_FROM = 65
# the shadow's polar sampling, in cell edges: along each ray, across rays at the farthest
# visible cell, and how far before a cell's centre an obstacle must lie to hide it (half a
# cell's diagonal and a little more: a cell never hides itself)
SHADOW_STEP_CELLS = 0.35
SHADOW_ARC_CELLS = 0.5
SHADOW_MARGIN_CELLS = 0.75
# a published obstacle casts a shadow when at least this many of its 8 neighbours are obstacles too:
# a surface, not a speck (a lone return of clutter, a ghost or a pole hides no wedge)
SHADOW_MIN_NEIGHBOURS = 2


@dataclass
class FovConfig:
    """The radar's horizontal field of view: a BEV cell is visible when its centre, seen from
    the radar (at the radar's height), lies within +-``azimuth_half_deg`` of the radar's x
    axis and between ``min_range_m`` and ``max_range_m`` (horizontal distance)."""

    azimuth_half_deg: float = 56.0
    max_range_m: float = 80.0
    min_range_m: float = 0.0

    def validate(self) -> None:
        if not 0.0 < self.azimuth_half_deg <= 180.0:
            raise RollsError(f"fov.azimuth_half_deg must be in (0, 180], got {self.azimuth_half_deg}")
        if not 0.0 <= self.min_range_m < self.max_range_m:
            raise RollsError(f"fov: need 0 <= min_range_m < max_range_m, got {self.min_range_m}, {self.max_range_m}")


@dataclass
class ObstacleConfig:
    """Which z band of the occupancy makes the BEV obstacle grid (see the module docstring).

    ``band``: (low, high) metres, above the ground (``reference: ground``) or grid-frame z
    (``reference: grid``). ``ground_z``: grid-frame ground height that replaces the mounting
    ground when set. ``ground_estimate``: ``on`` takes a per-frame ground estimate (needs >=
    ``min_ground_cells`` visible columns showing an occupied voxel) when it lies within
    ``max_ground_deviation_m`` of the mounting ground, ``off`` always uses the mounting ground,
    ``auto`` is off for a ground-aligned grid (its ground is z = 0) and on for a legacy grid;
    ``terrain`` stands the band on a per-column ground that follows the terrain
    (:func:`terrain_estimate`: rising at most ``terrain_slope`` per metre from the mounting
    ground under the radar and from column to column).
    ``occupied``: probability at which a voxel counts as occupied for those estimates.
    ``return_floor``: the least value (0..100) of a visible cell holding a radar return at
    obstacle height. ``occlusion``: ``unknown`` publishes -1 for a cell that would be free (at
    least ``occlusion_keep_free``, below ``FREE_BELOW``) but lies behind a published obstacle, seen
    from the radar (module docstring); ``off`` publishes the model's value there.
    ``saturated_reach``: a scan that filled the radar's detection list is cut at its reach
    (the ``reach_m`` of :meth:`Predictor.predict`; off by default, a trade measured in
    docs/readme/model.md); False publishes the model's value there."""

    reference: str = "ground"
    band: tuple[float, float] = (0.25, 2.0)
    ground_estimate: str = "auto"
    max_ground_deviation_m: float = 0.4
    ground_z: float | None = None
    occupied: float = 0.5
    min_ground_cells: int = 20
    return_floor: int = 65
    terrain_slope: float = 0.2
    occlusion: str = "unknown"
    occlusion_keep_free: int = 8
    saturated_reach: bool = False

    def validate(self) -> None:
        if self.reference not in ("ground", "grid"):
            raise RollsError(f"obstacle.reference must be 'ground' or 'grid', got {self.reference!r}")
        if not self.band[0] < self.band[1]:
            raise RollsError(f"obstacle.band must be (low, high) with low < high, got {self.band!r}")
        if not 0.0 < self.occupied < 1.0:
            raise RollsError(f"obstacle.occupied must be in (0, 1), got {self.occupied}")
        if self.ground_estimate not in GROUND_ESTIMATES:
            raise RollsError(f"obstacle.ground_estimate must be one of {', '.join(GROUND_ESTIMATES)}, "
                             f"got {self.ground_estimate!r}")
        if not self.max_ground_deviation_m >= 0.0:
            raise RollsError(f"obstacle.max_ground_deviation_m must be >= 0, got {self.max_ground_deviation_m}")
        if not 0.0 <= self.terrain_slope <= 1.0:
            raise RollsError(f"obstacle.terrain_slope must be in [0, 1] (rise per metre), got {self.terrain_slope}")
        if self.occlusion not in OCCLUSIONS:
            raise RollsError(f"obstacle.occlusion must be one of {', '.join(OCCLUSIONS)}, got {self.occlusion!r}")
        if not 0 <= self.occlusion_keep_free <= FREE_BELOW:
            raise RollsError(f"obstacle.occlusion_keep_free must be in 0..{FREE_BELOW} (0: every shadowed free cell "
                             f"is unknown), got {self.occlusion_keep_free}")
        if not FREE_BELOW <= self.return_floor <= 100:
            raise RollsError(f"obstacle.return_floor must be in {FREE_BELOW}..100 (below {FREE_BELOW} "
                             f"is free to Nav2), got {self.return_floor}")

    def estimates_ground(self, grid: GridSpec) -> bool:
        """Whether the band may stand on the frame's own ground estimate over ``grid``."""
        return self.ground_estimate == "on" or (self.ground_estimate == "auto" and not grid.ground_aligned)

    def band_z(self, ground_z):
        """The band as grid-frame z ``(low, high)`` (m) over the ground ``ground_z`` (a float, or
        an ``[X, Y]`` per-column ground: then two arrays)."""
        if self.reference == "grid":
            return float(self.band[0]), float(self.band[1])
        return ground_z + self.band[0], ground_z + self.band[1]


@dataclass
class OccupancyResult:
    """One frame's output. All arrays are over the grid of :attr:`Predictor.grid`.

    occupancy [X, Y, Z] float32: occupancy probability per voxel.
    obstacle_grid [X, Y] int8: 0..100 obstacle probability in the z band, -1 outside ``visible``
        and in the radar's shadow (``obstacle.occlusion``).
    height_map [X, Y] float32: predicted surface height, metres, z in the grid frame.
    visible [X, Y] bool: inside the radar's field of view and range.
    bev_seg [X, Y] uint8 class ids, or None when the model has no BEV segmentation head.
    ground_z: grid-frame ground height the obstacle band was measured from (m), or None; with
        ``ground_estimate: terrain`` the mounting ground, the per-column ground in ``ground_map``.
    ground_source: which ground that is: ``"frame"`` (this frame's estimate, agreeing with the
        mounting ground), ``"mount"`` (the mounting ground), ``"terrain"`` (``ground_map``), or
        None (``reference: grid``).
    ground_map [X, Y] float64: the per-column ground (grid z, m) of ``ground_estimate: terrain``, else None.
    reach_m: the reach of a full detection list the grid was cut at
        (:func:`rolls_core.sensors.saturated_reach`), or None.
    timings: stage -> milliseconds (encode, backbone, occupancy, obstacle, total; bev_seg: the
        segmentation U-Net, when the model has that head).
    """

    occupancy: np.ndarray
    obstacle_grid: np.ndarray
    height_map: np.ndarray
    visible: np.ndarray
    bev_seg: np.ndarray | None = None
    ground_z: float | None = None
    ground_source: str | None = None
    ground_map: np.ndarray | None = None
    timings: dict[str, float] = field(default_factory=dict)
    reach_m: float | None = None


class RadarPose:
    """The radar's pose in the grid frame: ``xyz [3]`` (m) and ``rpy [3]`` (rad, roll pitch yaw),
    float64, with the float32 transform :meth:`to_grid` applies to radar-frame points."""

    def __init__(self, xyz, rpy):
        self.xyz = np.asarray(xyz, dtype=np.float64).reshape(3)
        self.rpy = np.asarray(rpy, dtype=np.float64).reshape(3)
        # points are rows: p' = p R^T + t, in float32 like the points
        self._rotation_t = np.ascontiguousarray(rpy_to_matrix(self.rpy).astype(np.float32).T)
        self._translation = self.xyz.astype(np.float32)

    def to_grid(self, points: np.ndarray) -> np.ndarray:
        """``points [N, >=3]`` float32, radar frame -> a new array in the grid frame: xyz rotated and
        shifted, the other columns (power, Doppler: frame-independent scalars) unchanged."""
        out = points.copy()
        out[:, :3] = points[:, :3] @ self._rotation_t + self._translation
        return out


def visible_cells(grid: GridSpec, fov: FovConfig, xyz, rpy) -> np.ndarray:
    """``[X, Y]`` bool: BEV cells the radar at pose (``xyz`` m, ``rpy`` rad, in the grid frame) can see."""
    X, Y, _ = grid.shape
    cx, cy = np.meshgrid(grid.axis_centers(0), grid.axis_centers(1), indexing="ij")
    t = np.asarray(xyz, dtype=np.float64).reshape(3)
    p = np.stack([cx, cy, np.full_like(cx, t[2])], axis=-1) - t  # cell centres at the radar's height
    d = p @ rpy_to_matrix(rpy)  # R^T p: into the radar frame
    rng = np.hypot(d[..., 0], d[..., 1])
    az = np.degrees(np.arctan2(d[..., 1], d[..., 0]))
    return (np.abs(az) <= fov.azimuth_half_deg) & (rng <= fov.max_range_m) & (rng >= fov.min_range_m)


class RadarShadow:
    """Which visible BEV cells lie behind an obstacle, seen from the radar at ``radar_xy`` (grid
    frame, m), for the visible cells ``visible [X, Y]`` of ``grid``.

    The cells are resampled onto polar rays from the radar (``SHADOW_STEP_CELLS`` apart along a
    ray, rays ``SHADOW_ARC_CELLS`` apart at the farthest visible cell); along each ray a running
    OR of the blocking cells gives, for every visible cell, whether the ray through its centre
    crossed a blocking cell at least ``SHADOW_MARGIN_CELLS`` before it. Heights are not used: an
    obstacle in the band hides what lies behind it in the band from a radar mounted inside the
    band (a car 1.5 m tall seen from 0.8 m hides the band up to 2 m from 1.7 times its distance
    on, and its lower part right behind it). The tables depend on the pose and the field of view
    only; :func:`radar_shadow` caches them."""

    def __init__(self, grid: GridSpec, radar_xy, visible: np.ndarray):
        X, Y = grid.bev_shape
        cell = float(min(grid.voxel_size[0], grid.voxel_size[1]))
        rx, ry = (float(v) for v in np.asarray(radar_xy, np.float64).reshape(-1)[:2])
        cx, cy = np.meshgrid(grid.axis_centers(0), grid.axis_centers(1), indexing="ij")
        vis = np.flatnonzero(np.asarray(visible, bool).reshape(-1))
        self._size = X * Y
        self._vis = vis
        dx, dy = cx.reshape(-1)[vis] - rx, cy.reshape(-1)[vis] - ry
        r = np.hypot(dx, dy)
        if vis.size == 0:
            self._rays = np.zeros((0, 0), np.int32)
            self._lookup, self._near = np.zeros(0, np.int32), np.zeros(0, bool)
            return
        a0 = float(np.arctan2(dy.sum(), dx.sum())) if np.hypot(dy.sum(), dx.sum()) > 1e-9 else 0.0
        a = np.angle(np.exp(1j * (np.arctan2(dy, dx) - a0)))  # about the mean direction: no wrap inside
        r_max = float(r.max()) + cell
        n_r = int(np.ceil(r_max / (SHADOW_STEP_CELLS * cell))) + 1
        a_lo, a_hi = float(a.min()), float(a.max())
        n_a = max(2, int(np.ceil((a_hi - a_lo) * r_max / (SHADOW_ARC_CELLS * cell))) + 1)
        ray_a = a0 + np.linspace(a_lo, a_hi, n_a)
        ray_r = np.arange(n_r) * (SHADOW_STEP_CELLS * cell)
        px = rx + ray_r[None, :] * np.cos(ray_a)[:, None]
        py = ry + ray_r[None, :] * np.sin(ray_a)[:, None]
        i = np.floor((px - grid.x_range[0]) / grid.voxel_size[0]).astype(np.int64)
        j = np.floor((py - grid.y_range[0]) / grid.voxel_size[1]).astype(np.int64)
        inside = (i >= 0) & (i < X) & (j >= 0) & (j < Y)
        self._rays = np.where(inside, i * Y + j, self._size).astype(np.int32)  # [n_a, n_r] flat cell, or the sentinel
        k = np.floor((r - SHADOW_MARGIN_CELLS * cell) / (SHADOW_STEP_CELLS * cell)).astype(np.int64)
        ray = np.rint((a - a_lo) / max(a_hi - a_lo, 1e-12) * (n_a - 1)).astype(np.int64)
        self._lookup = (ray * n_r + np.clip(k, 0, n_r - 1)).astype(np.int32)
        self._near = k < 0  # nearer the radar than the margin: never hidden

    def hidden(self, blocking: np.ndarray) -> np.ndarray:
        """``[X, Y]`` bool: visible cells behind a cell of ``blocking [X, Y]`` (bool)."""
        out = np.zeros(self._size, bool)
        if self._vis.size:
            b = np.append(np.asarray(blocking, bool).reshape(-1), False)[self._rays]
            behind = np.logical_or.accumulate(b, axis=1).reshape(-1)
            out[self._vis] = behind[self._lookup] & ~self._near
        return out.reshape(np.shape(blocking))


def solid_cells(cells: np.ndarray, min_neighbours: int = SHADOW_MIN_NEIGHBOURS) -> np.ndarray:
    """``[X, Y]`` bool: the cells of ``cells [X, Y]`` (bool) with at least ``min_neighbours`` of
    their 8 neighbours in ``cells`` too."""
    c = np.asarray(cells, bool)
    p = np.pad(c, 1).astype(np.uint8)
    X, Y = c.shape
    n = sum(p[1 + di:1 + di + X, 1 + dj:1 + dj + Y] for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj)
    return c & (n >= min_neighbours)


_SHADOWS: dict = {}
_SHADOWS_LOCK = threading.Lock()


def radar_shadow(grid: GridSpec, radar_xy, visible: np.ndarray) -> RadarShadow:
    """The :class:`RadarShadow` of the radar at ``radar_xy`` over ``visible``, built once per pose
    and field of view (the last few kept)."""
    xy = tuple(round(float(v), 6) for v in np.asarray(radar_xy, np.float64).reshape(-1)[:2])
    key = (grid, xy, np.packbits(np.asarray(visible, bool)).tobytes())
    with _SHADOWS_LOCK:  # the node's worker and a caller's thread may share it
        shadow = _SHADOWS.get(key)
        if shadow is None:
            if len(_SHADOWS) >= 8:
                _SHADOWS.pop(next(iter(_SHADOWS)))
            shadow = _SHADOWS[key] = RadarShadow(grid, xy, visible)
    return shadow


def _bands_overlap_grid(grid: GridSpec, lo: float, hi: float) -> bool:
    return lo < grid.z_range[1] and hi > grid.z_range[0]


def occupancy_height(occupancy, grid: GridSpec, ground_z: float, threshold: float = 0.5) -> np.ndarray:
    """``[X, Y]`` float32 height map (grid z, m) of ``occupancy [X, Y, Z]``: the centre of each
    column's highest voxel with ``p >= threshold``, at least ``ground_z``; ``ground_z`` where no
    voxel reaches the threshold. The centre is the estimate of a surface known only to lie in
    the voxel with the least mean error (its top face overstates a road by half a voxel)."""
    occ = np.asarray(occupancy) >= threshold
    Z = grid.shape[2]
    highest = Z - 1 - np.argmax(occ[:, :, ::-1], axis=2)
    centre = grid.z_range[0] + (highest + 0.5) * grid.voxel_size[2]
    return np.where(occ.any(axis=2), np.maximum(centre, ground_z), ground_z).astype(np.float32)


def _lowest_run_top(grid: GridSpec, cfg: ObstacleConfig, occupancy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(top [X, Y] float64, has [X, Y] bool)``: grid z of the top face of each column's lowest
    run of voxels with p >= ``cfg.occupied`` (what lies under a surface is occupied too: occupied
    queries sit behind the LiDAR hits), and whether the column has such a voxel."""
    Z = grid.shape[2]
    occ = occupancy >= cfg.occupied
    started = np.zeros(grid.bev_shape, dtype=bool)
    top = np.full(grid.bev_shape, Z)  # index of the first free voxel above the run
    for k in range(Z):  # layer by layer, [X, Y] at a time
        layer = occ[:, :, k]
        top[started & ~layer & (top == Z)] = k
        started |= layer
    faces = grid.z_range[0] + np.arange(Z + 1) * grid.voxel_size[2]
    return faces[top], started


def _cone_envelope(z: np.ndarray, step_x: float, step_y: float) -> np.ndarray:
    """``min over cells c' of z[c'] + step_x |i - i'| + step_y |j - j'|`` for every cell of ``z
    [X, Y]`` (inf where no cell is finite): the lower envelope of cones rising ``step`` per cell
    (L1), exact, as four cumulative minima (a min-plus distance transform)."""
    for axis, step in ((0, step_x), (1, step_y)):
        ramp = step * np.arange(z.shape[axis], dtype=np.float64)
        ramp = ramp[:, None] if axis == 0 else ramp[None, :]
        flip = (slice(None, None, -1), slice(None)) if axis == 0 else (slice(None), slice(None, None, -1))
        z = np.minimum.accumulate(z - ramp, axis=axis) + ramp  # from the lower indices
        z = np.minimum.accumulate((z + ramp)[flip], axis=axis)[flip] - ramp  # from the higher ones
    return z


def _neighbours_at_least(z: np.ndarray) -> np.ndarray:
    """``[X, Y]`` int: how many of each cell's 8 neighbours have ``z`` at least the cell's own (inf
    counts as higher: not a candidate; beyond the array's edge the edge cells repeat)."""
    X, Y = z.shape
    pad = np.pad(z, 1, mode="edge")
    count = np.zeros((X, Y), np.int64)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di or dj:
                count += pad[1 + di:X + 1 + di, 1 + dj:Y + 1 + dj] >= z - 1e-6
    return count


def terrain_estimate(grid: GridSpec, cfg: ObstacleConfig, occupancy: np.ndarray, visible: np.ndarray,
                     mount_ground_z: float, radar_xy=None) -> np.ndarray:
    """``[X, Y]`` float64 grid z (m) of a ground that follows the terrain, from ``occupancy [X, Y, Z]``.

    Each visible column's candidate is the centre of the top voxel of its lowest occupied run (the
    road, or the ground under an object with the object on it; the centre: the surface lies
    somewhere in that voxel, as for the height map). A candidate higher than the mounting ground
    ``mount_ground_z`` plus ``terrain_slope`` times the column's distance from the radar at
    ``radar_xy`` (grid frame, m; no such limit when None), plus one voxel, cannot be ground and is
    dropped. Then the ground is the lower envelope of the candidates seen through a slope cone,
    ``min over columns c' of candidate(c') + terrain_slope * L1 distance (m)``: an object standing
    on the road takes the road's height from the cells around it (rising at most
    ``terrain_slope`` per metre into a wide one), and the ground rises at most that from column to
    column. A column whose own candidate lies at most one voxel above that envelope, with at
    least 4 of its 8 neighbours as high, keeps its candidate: a road rising through the voxel
    layers steps up one layer at a time, faster than the cone from the layer below (the price: an
    obstacle at most one voxel high, about 0.6 m with 0.4 m voxels, and at least three cells
    wide is taken for ground). Without any candidate the ground is the mounting ground.
    The ground is kept low enough for the band's bottom to lie inside the grid. On flat ground it
    is the mounting ground wherever the model marks the road."""
    top, has = _lowest_run_top(grid, cfg, occupancy)
    vz = float(grid.voxel_size[2])
    z = np.where(has & visible, top - 0.5 * vz, np.inf)  # the surface lies in that voxel: its centre
    if radar_xy is not None:
        cx, cy = grid.axis_centers(0), grid.axis_centers(1)
        reach = cfg.terrain_slope * np.hypot(cx[:, None] - float(radar_xy[0]), cy[None, :] - float(radar_xy[1])) + vz
        z[z > mount_ground_z + reach] = np.inf
        np.maximum(z, mount_ground_z - reach, out=z)
    own = z.copy()
    z = _cone_envelope(z, cfg.terrain_slope * float(grid.voxel_size[0]), cfg.terrain_slope * float(grid.voxel_size[1]))
    # a column's own candidate within a voxel above the envelope is its ground when at least 4 of
    # its 8 neighbours stand as high: the road's voxel steps up one layer at a time (along a line
    # across the slope, the layer above ahead) while the cone from the layer below catches up; a
    # low object of one or two cells has fewer such neighbours and stays an obstacle
    z = np.where(np.isfinite(own) & (own <= z + vz + 1e-6) & (_neighbours_at_least(own) >= 4), own, z)
    z[~np.isfinite(z)] = mount_ground_z
    if cfg.reference == "ground":  # the band's bottom inside the grid (a voxel's worth of it)
        np.minimum(z, grid.z_range[1] - vz - cfg.band[0], out=z)
    return z


def band_ground(grid: GridSpec, cfg: ObstacleConfig, occupancy: np.ndarray, visible: np.ndarray,
                mount_ground_z: float, radar_xy=None):
    """``(ground_z, source)`` the band is measured from (module docstring): for ``ground_estimate:
    terrain`` the per-column ``[X, Y]`` ground of :func:`terrain_estimate` (``"terrain"``);
    otherwise this frame's estimate from ``occupancy [X, Y, Z]`` when it lies within
    ``max_ground_deviation_m`` of ``mount_ground_z`` (grid-frame z, m) and its band overlaps the
    grid (``"frame"``), else the mounting ground (``"mount"``, also whenever
    ``cfg.estimates_ground(grid)`` is False); ``(None, None)`` for ``reference: grid``."""
    if cfg.reference == "grid":
        return None, None
    if cfg.ground_estimate == "terrain":
        return terrain_estimate(grid, cfg, occupancy, visible, float(mount_ground_z), radar_xy), "terrain"
    if not cfg.estimates_ground(grid):
        return float(mount_ground_z), "mount"
    top, started = _lowest_run_top(grid, cfg, occupancy)
    has = started & visible
    if int(has.sum()) >= cfg.min_ground_cells:
        estimate = float(np.median(top[has]))
        if abs(estimate - mount_ground_z) <= cfg.max_ground_deviation_m \
                and _bands_overlap_grid(grid, *cfg.band_z(estimate)):
            return estimate, "frame"
    return float(mount_ground_z), "mount"


def band_grid(grid: GridSpec, cfg: ObstacleConfig, occupancy: np.ndarray, visible: np.ndarray,
              ground_z: float | None, radar_points: np.ndarray | None = None, radar_xy=None) -> np.ndarray:
    """``[X, Y]`` int8 obstacle grid: the peak of ``occupancy [X, Y, Z]`` over the band above
    ``ground_z`` (a float, or an ``[X, Y]`` per-column ground; see :func:`band_ground`), -1 outside
    ``visible [X, Y]``, and at least ``cfg.return_floor`` in visible cells holding a point of
    ``radar_points [N, >=3]`` (grid frame, m; NaN rows ignored) whose z lies in the band. Over a
    per-column ground a voxel is in the band from its centre up (not its top): the voxel holding
    a sloping road reaches up to a voxel above the road, and is not an obstacle; on flat ground the
    two rules take the same voxels. With ``cfg.occlusion`` ``unknown`` and ``radar_xy`` (the
    radar's grid-frame xy) given, a cell from ``cfg.occlusion_keep_free`` up to below ``FREE_BELOW``
    behind a :func:`solid_cells` cell of at least ``OCCUPIED_FROM`` (:class:`RadarShadow`) is -1: the
    radar did not see it."""
    lo, hi = cfg.band_z(ground_z)
    vz = grid.voxel_size[2]
    z_lo = grid.z_range[0] + np.arange(grid.shape[2]) * vz  # voxel bottoms
    per_column = np.ndim(lo) > 0
    if per_column:  # each column's own band, from the first voxel whose centre lies in it; layer by layer
        peak = np.zeros(grid.bev_shape, np.float32)
        for k in np.nonzero(grid.layers_overlapping(np.min(lo), np.max(hi)))[0]:
            np.maximum(peak, np.where((z_lo[k] + 0.5 * vz >= lo) & (z_lo[k] < hi), occupancy[:, :, k], 0.0), out=peak)
        out = np.rint(peak * 100.0).astype(np.int8)
    else:
        in_band = np.nonzero(grid.layers_overlapping(lo, hi))[0]
        if in_band.size:
            peak = occupancy[:, :, in_band[0]].copy()
            for k in in_band[1:]:  # layer by layer: a max over a short strided last axis is 15x slower
                np.maximum(peak, occupancy[:, :, k], out=peak)
            out = np.rint(peak * 100.0).astype(np.int8)
        else:  # the band misses the grid (refused at start for the mounting ground): nothing is known
            out = np.full(grid.bev_shape, -1, dtype=np.int8)
    if radar_points is not None and len(radar_points):
        p = np.asarray(radar_points)
        if per_column:
            p = p[grid.in_bounds(p)]
            ij = grid.point_to_cell(p)
            keep = (p[:, 2] >= lo[ij[:, 0], ij[:, 1]]) & (p[:, 2] < hi[ij[:, 0], ij[:, 1]])
            p, ij = p[keep], ij[keep]
        else:
            p = p[(p[:, 2] >= lo) & (p[:, 2] < hi)]  # at obstacle height (False for NaN) first: few rows stay
            p = p[grid.in_bounds(p)]
            ij = grid.point_to_cell(p) if p.shape[0] else None
        if p.shape[0]:
            cells = ij[:, 0] * grid.shape[1] + ij[:, 1]  # flat indices; a repeated one gets the same value
            flat = out.reshape(-1)
            flat[cells] = np.maximum(flat[cells], cfg.return_floor)
    out[~visible] = -1
    if cfg.occlusion == "unknown" and radar_xy is not None:
        blocking = out >= OCCUPIED_FROM
        if np.count_nonzero(blocking) > SHADOW_MIN_NEIGHBOURS:
            hidden = radar_shadow(grid, radar_xy, visible).hidden(solid_cells(blocking))
            out[hidden & (out >= cfg.occlusion_keep_free) & (out < FREE_BELOW)] = -1
    return out


def obstacle_band(grid: GridSpec, cfg: ObstacleConfig, occupancy: np.ndarray, visible: np.ndarray,
                  mount_ground_z: float, radar_points: np.ndarray | None = None, radar_xy=None):
    """``(obstacle [X, Y] int8, ground_z)``: the published obstacle grid of ``occupancy [X, Y, Z]``
    (module docstring), with the ground of :func:`band_ground` (None for ``reference: grid``; an
    ``[X, Y]`` array for ``ground_estimate: terrain``, its slope limit measured from the radar at
    ``radar_xy``) over the mounting ground ``mount_ground_z`` (grid-frame z, m), and the
    radar-return floor from ``radar_points [N, >=3]`` (grid frame) when given. Pure."""
    ground, _ = band_ground(grid, cfg, occupancy, visible, mount_ground_z, radar_xy)
    return band_grid(grid, cfg, occupancy, visible, ground, radar_points, radar_xy), ground


def mounting_ground(grid: GridSpec, cfg: ObstacleConfig, radar_z: float, ground_z: float | None = None) -> float:
    """Grid-frame z (m) of the band's ground under a radar at grid-frame height ``radar_z``:
    ``cfg.ground_z`` when set, else ``ground_z`` (the mount's ground, :func:`radar_mount`), else
    0.0 on a ground-aligned grid. Raises :class:`RollsError` when the radar lies outside the
    grid's z range or not above that ground, the band over it misses the grid, or a legacy grid
    has no ground."""
    z0, z1 = grid.z_range
    if not z0 <= radar_z <= z1:
        raise RollsError(f"radar pose: z {radar_z:g} m lies outside the grid's z range [{z0:g}, {z1:g}] m "
                         "(check radar_to_grid.xyz)")
    ground = cfg.ground_z if cfg.ground_z is not None else ground_z
    if ground is None and grid.ground_aligned:
        ground = 0.0
    if ground is None:
        raise RollsError(f"radar pose: the ground under the radar is unknown in the legacy grid frame "
                         f"{grid.frame_id!r} (give the grid's pose in the base frame, legacy.grid_in_base, "
                         "or obstacle.ground_z)")
    ground = float(ground)
    if cfg.reference == "ground" and not radar_z > ground:
        raise RollsError(f"radar pose: the radar (z {radar_z:g} m) is not above the ground (z {ground:g} m, "
                         "obstacle.ground_z)")
    lo, hi = cfg.band_z(ground)
    if not _bands_overlap_grid(grid, lo, hi):
        where = f"over the ground at z {ground:g} m " if cfg.reference == "ground" else ""
        raise RollsError(f"obstacle band: z [{lo:g}, {hi:g}] m {where}lies outside the grid's z range "
                         f"[{z0:g}, {z1:g}] m: every cell would be free (check radar_to_grid.xyz "
                         "and obstacle.band)")
    return ground


def _unknown_grid_pose(grid: GridSpec) -> RollsError:
    return RollsError(f"radar pose: the model's grid is the legacy sensor frame {grid.frame_id!r} and the checkpoint "
                      "does not record that frame's pose in the base frame: set legacy.grid_in_base.xyz and .rpy "
                      "(the pose of that frame in base_footprint: the training LiDAR's mount)")


def radar_mount(grid: GridSpec, cfg: ObstacleConfig, t_base_grid: np.ndarray | None, xyz, rpy
                ) -> tuple["RadarPose", float]:
    """``(grid-frame RadarPose, mounting ground z)`` of the radar mounted at ``xyz`` (m), ``rpy``
    (rad) in the base frame, with the grid pose ``t_base_grid`` of :func:`grid_pose_in_base`. Raises
    :class:`RollsError` for a non-finite pose, a radar not above the ground (base z <= 0), outside
    the grid, a legacy grid without ``t_base_grid``, or a band outside the grid
    (:func:`mounting_ground`)."""
    xyz, rpy = np.asarray(xyz, dtype=np.float64).reshape(-1), np.asarray(rpy, dtype=np.float64).reshape(-1)
    if xyz.shape != (3,) or rpy.shape != (3,) or not (np.isfinite(xyz).all() and np.isfinite(rpy).all()):
        raise RollsError(f"radar pose: need finite xyz (3) and rpy (3), got {xyz.tolist()}, {rpy.tolist()}")
    if t_base_grid is None:
        raise _unknown_grid_pose(grid)
    if not xyz[2] > 0.0:
        raise RollsError(f"radar pose: z {xyz[2]:g} m puts the radar on or below the ground (radar_to_grid is the "
                         "mounting pose in the ground-aligned base frame: z is the height above the ground)")
    t = invert(t_base_grid) @ from_xyz_rpy([*xyz, *rpy])
    pose = RadarPose(*to_xyz_rpy(t)) if not grid.ground_aligned else RadarPose(xyz, rpy)
    if not grid.in_bounds(pose.xyz[None])[0]:
        lo, hi = grid.lower, grid.upper
        raise RollsError(f"radar pose: the radar at {np.round(pose.xyz, 3).tolist()} m (grid frame "
                         f"{grid.frame_id!r}) lies outside the grid x [{lo[0]:g}, {hi[0]:g}) y [{lo[1]:g}, "
                         f"{hi[1]:g}) z [{lo[2]:g}, {hi[2]:g}) m (check radar_to_grid.xyz)")
    ground = None if grid.ground_aligned else float(ground_plane_z(t_base_grid, pose.xyz[:2]))
    return pose, mounting_ground(grid, cfg, float(pose.xyz[2]), ground)


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """A copy of ``model`` (eval mode) with every Conv2d -> BatchNorm2d pair folded into one conv."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    model = copy.deepcopy(model).eval()
    for mod in model.modules():
        if isinstance(mod, nn.Sequential):
            for i in range(len(mod) - 1):
                if isinstance(mod[i], nn.Conv2d) and isinstance(mod[i + 1], nn.BatchNorm2d):
                    mod[i] = fuse_conv_bn_eval(mod[i], mod[i + 1])
                    mod[i + 1] = nn.Identity()
    return model


_MALLOC_TUNED = False


def _keep_freed_memory() -> None:
    """Ask glibc to reuse freed heap memory instead of returning large blocks to the OS: torch's
    CPU allocator has no cache, so each multi-MB activation otherwise costs fresh page faults
    (measured: about 10% of the CPU time of a predict). Process-wide and harmless; skipped off glibc."""
    global _MALLOC_TUNED
    if _MALLOC_TUNED:
        return
    _MALLOC_TUNED = True
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 1 << 30)  # M_MMAP_THRESHOLD: big blocks from the heap, not mmap
        libc.mallopt(-1, 1 << 30)  # M_TRIM_THRESHOLD: don't give freed heap back
    except (OSError, AttributeError):
        pass


class Predictor:
    """Loaded model + everything per-frame inference needs. Not thread-safe: one per thread.

    Build with :meth:`from_checkpoint`. ``predict(points [N, 5] float32, grid frame)`` returns an
    :class:`OccupancyResult`; :meth:`to_grid` maps radar-frame points into the grid frame with
    the radar pose of :meth:`set_radar_pose` (:attr:`radar_pose`, grid frame).

    ``grid_in_base``: ``{"xyz": [3] m, "rpy": [3] rad}``, the pose of a legacy grid's frame in the
    base frame when the checkpoint does not record it (:func:`grid_pose_in_base`). ``radar_mount``:
    ``(xyz, rpy)`` base-frame mounting pose to start with (default: the checkpoint's
    ``inference["radar_pose"]``, else :data:`DEFAULT_RADAR_MOUNT`). A legacy grid whose pose in
    the base frame is unknown starts without a radar pose (with a ``radar_mount`` given, it raises
    :class:`RollsError` naming the fix, as :meth:`set_radar_pose` does); only
    :meth:`set_radar_pose_in_grid` works there.

    ``backend``: ``torch`` (the fast or naive path here) or ``onnxruntime``: everything after the
    TPV encoder runs as the exported graph of :mod:`rolls_core.export` in an onnxruntime session
    with ``threads`` intra-op threads (CPU only, fast mode); ``onnx_path`` names an exported file,
    else one is exported into the cache on first use. Same outputs within 1e-4 (probabilities);
    its timings put the whole graph under ``backbone`` (``occupancy`` is then only the copy-out).
    """

    def __init__(self, ckpt: Checkpoint, device: str = "cpu", threads: int | None = None, mode: str = "fast",
                 fov: FovConfig | dict | None = None, obstacle: ObstacleConfig | dict | None = None,
                 chunk_voxels: int = 8192, grid_in_base: dict | None = None, radar_mount=None,
                 backend: str = "torch", onnx_path: str | Path | None = None, height_source: str | None = None,
                 precision: str = "fp32"):
        if mode not in MODES:
            raise RollsError(f"predictor: mode must be one of {MODES}, got {mode!r}")
        if backend not in BACKENDS:
            raise RollsError(f"predictor: backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        if backend == "onnxruntime" and (mode != "fast" or not str(device).startswith("cpu")):
            raise RollsError(f"predictor: backend onnxruntime runs the fast path on the cpu, got mode {mode!r} "
                             f"on device {device!r}")
        if precision not in PRECISIONS:
            raise RollsError(f"predictor: precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        if precision == "bf16" and backend != "torch":
            raise RollsError(f"predictor: precision bf16 needs the torch backend, got backend {backend!r}")
        if threads is not None:
            if int(threads) < 1:
                raise RollsError(f"predictor: threads must be >= 1, got {threads}")
            torch.set_num_threads(int(threads))
        if str(device).startswith("cpu"):
            _keep_freed_memory()
        self.ckpt, self.mode, self.device = ckpt, mode, torch.device(device)
        self.grid: GridSpec = ckpt.grid
        self.model_id: str = ckpt.model_id
        # published p = sigmoid(logit / T + b) (the checkpoint's calibration); identity skips both ops
        self.temperature, self.bias = ckpt.temperature_bias
        self._calibrated = (self.temperature, self.bias) != (1.0, 0.0)
        inf = ckpt.inference or {}
        # what /rolls/height comes from (module docstring): given here, else the checkpoint's, else occupancy
        self.height_source = str(height_source or inf.get("height_source") or "occupancy")
        if self.height_source not in HEIGHT_SOURCES:
            raise RollsError(f"predictor: height source must be one of {', '.join(HEIGHT_SOURCES)}, "
                             f"got {self.height_source!r}")
        # scans per input the model was trained for (the node / replay / eval default); 1: single scan
        self.temporal_k = int(inf.get("temporal_k", 1))
        self.age_feature = bool(ckpt.model_config.age_feature)
        # given here, else the checkpoint's defaults, else the dataclass defaults (obstacle: key by key)
        self.fov = fov if isinstance(fov, FovConfig) else from_dict(FovConfig, inf.get("fov") if fov is None else fov, "fov")
        self.model_fov = self.fov  # the model's own; set_field_of_view narrows self.fov to a sensor's
        self.obstacle = (obstacle if isinstance(obstacle, ObstacleConfig) else
                         from_dict(ObstacleConfig, {**(inf.get("obstacle") or {}), **(obstacle or {})}, "obstacle"))
        self.obstacle.validate()
        self.grid_in_base = grid_pose_in_base(self.grid, inf.get("grid_in_base"), grid_in_base,
                                              f"checkpoint {ckpt.model_id}")
        model = ckpt.build_model(self.device)
        self.model = fold_batchnorm(model) if mode == "fast" else model
        for p in self.model.parameters():
            p.requires_grad_(False)
        # the plane backbones this predictor runs (module docstring: precision); auto: bf16 where native
        self.precision = ("bf16" if backend == "torch" and native_bf16() else "fp32") if precision == "auto" else precision
        self._backbones = (nn.ModuleDict({p: _Bf16Backbone(b) if p == "bev" else b
                                          for p, b in self.model.backbones.items()})
                           if self.precision == "bf16" else self.model.backbones)
        X, Y, Z = self.grid.shape
        head = self.model.occ_head
        # per-voxel layers after the plane-projected first one: (weight, bias) of each Linear
        self._layers = [(m.weight, m.bias) for m in head.rest if isinstance(m, nn.Linear)]
        widths = [head.first.out_features] + [w.shape[0] for w, _ in self._layers]
        # X rows per slab, so a slab's hidden features (slab * Z * H * Y floats) stay in cache
        self._slab = max(1, min(X, chunk_voxels // (Y * Z)))
        n = self._slab * Z
        self._hidden = [torch.empty(n, w, Y, device=self.device) for w in widths[:-1]]
        self._logits = torch.empty(X, Z, Y, device=self.device)
        self._batch0 = torch.zeros(0, dtype=torch.int64, device=self.device)
        self._centres = None  # naive mode: [1, X*Y*Z, 3] voxel centres, built on first use
        # BEV segmentation head (rolls_core.model.downstream): its z-attention pooling runs on each
        # slab's occupancy features (the first hidden layer, after ReLU) inside the fast loop
        heads = getattr(self.model, "heads", None)
        self._seg = heads["bev_seg"] if heads is not None and "bev_seg" in heads else None
        self.has_bev_seg = self._seg is not None
        self._columns = self._bev_feat = None
        self._pending_planes = None  # planes of a predict(..., bev_seg=False) awaiting finish_bev_seg()
        self._pending_seg = None  # onnxruntime: the graph's bev_seg of such a predict
        self.backend = backend
        self._onnx = None
        if backend == "onnxruntime":
            from .export import OnnxBackend

            self._onnx = OnnxBackend(ckpt, int(threads) if threads is not None else torch.get_num_threads(), onnx_path)
        if self.has_bev_seg:  # occupancy features [X', Y', Z, H] of the head's columns (every bev_stride-th
            st = self._seg.stride  # in x and y), gathered slab by slab and pooled once per frame (few large ops)
            self._columns = torch.empty(-(-X // st), -(-Y // st), Z, widths[0], device=self.device)
        self.radar_pose: RadarPose | None = None
        self.mount_ground_z: float | None = None
        self.visible: np.ndarray | None = None
        if radar_mount is not None or self.grid_in_base is not None:  # a mount given here must convert
            pose = inf.get("radar_pose") or {}
            self.set_radar_pose(*(radar_mount or (pose.get("xyz", DEFAULT_RADAR_MOUNT[0]),
                                                  pose.get("rpy", DEFAULT_RADAR_MOUNT[1]))))

    @classmethod
    def from_checkpoint(cls, path: str | Path | None, device: str = "cpu", threads: int | None = None,
                        mode: str = "fast", backend: str = "torch", **kwargs) -> "Predictor":
        """Load ``path`` (``None``: the bundled ``rolls_core/weights/default.pt``); ``backend``:
        ``torch`` or ``onnxruntime`` (class docstring)."""
        return cls(load(path, map_location="cpu"), device=device, threads=threads, mode=mode, backend=backend,
                   **kwargs)

    def check_radar_pose(self, xyz, rpy) -> float:
        """The mounting ground (grid-frame z, m) of the radar mounted at ``xyz`` (m), ``rpy`` (rad)
        in the base frame, changing nothing; :class:`RollsError` for a pose :meth:`set_radar_pose`
        refuses (:func:`radar_mount`)."""
        return radar_mount(self.grid, self.obstacle, self.grid_in_base, xyz, rpy)[1]

    def set_radar_pose(self, xyz, rpy) -> None:
        """The radar's mounting pose in the ground-aligned base frame (metres, radians roll pitch
        yaw: a URDF's numbers), for a ground-aligned and a legacy grid alike; :attr:`radar_pose` is
        it in the grid frame (:func:`radar_mount`). Recomputes ``visible`` and :attr:`mount_ground_z`
        (grid-frame z of the ground under the radar). Raises :class:`RollsError` (module docstring)."""
        pose, ground = radar_mount(self.grid, self.obstacle, self.grid_in_base, xyz, rpy)
        self._take_pose(pose, ground)

    def set_radar_pose_in_grid(self, xyz, rpy) -> None:
        """The radar's pose already in the grid frame (m, rad), for callers that read it from a
        bag in that frame (evaluation); the mounting ground is ``obstacle.ground_z`` when set, else
        0.0 on a ground-aligned grid (:func:`mounting_ground`, which raises :class:`RollsError`)."""
        xyz, rpy = np.asarray(xyz, dtype=np.float64).reshape(-1), np.asarray(rpy, dtype=np.float64).reshape(-1)
        if xyz.shape != (3,) or rpy.shape != (3,) or not (np.isfinite(xyz).all() and np.isfinite(rpy).all()):
            raise RollsError(f"radar pose: need finite xyz (3) and rpy (3), got {xyz.tolist()}, {rpy.tolist()}")
        self._take_pose(RadarPose(xyz, rpy), mounting_ground(self.grid, self.obstacle, float(xyz[2])))

    def set_field_of_view(self, fov: FovConfig) -> None:
        """A new field of view (e.g. :func:`rolls_core.sensors.sensor_fov` of the radar's sensor preset): ``visible``
        follows at the current pose."""
        fov.validate()
        self.fov = fov
        if self.radar_pose is not None:
            self.visible = visible_cells(self.grid, self.fov, self.radar_pose.xyz, self.radar_pose.rpy)

    def _take_pose(self, pose: "RadarPose", ground: float) -> None:
        self.radar_pose, self.mount_ground_z = pose, ground
        self.visible = visible_cells(self.grid, self.fov, pose.xyz, pose.rpy)
        self._ranges = None

    def cell_range(self) -> np.ndarray:
        """``[X, Y]`` horizontal distance (m) of each BEV cell's centre from the radar (computed once
        per pose; the cells a ``reach_m`` of :meth:`predict` cuts are those farther than it)."""
        if getattr(self, "_ranges", None) is None:
            c = self.grid.voxel_centers()[:, :, 0, :2]
            self._ranges = np.hypot(c[..., 0] - self.radar_pose.xyz[0], c[..., 1] - self.radar_pose.xyz[1])
        return self._ranges

    def _require_pose(self) -> "RadarPose":
        if self.radar_pose is None:  # only a legacy grid of unknown pose starts without one
            raise _unknown_grid_pose(self.grid)
        return self.radar_pose

    def to_grid(self, points: np.ndarray) -> np.ndarray:
        """``points [N, 5]`` float32 x y z power doppler in the radar frame -> grid frame, by the
        radar pose (:meth:`RadarPose.to_grid`); what :meth:`predict` takes."""
        return self._require_pose().to_grid(points)

    # ---- the per-frame path --------------------------------------------------------------
    def _points(self, points) -> torch.Tensor:
        """``points [N, 5]`` (grid frame; ``[N, 6]`` with the age in s last for a model with the age
        feature, which takes ``[N, 5]`` as age 0) -> float32 rows that are finite and
        within :data:`msg_adapters.DEFAULT_LIMITS` (range from the radar), so a caller that skips
        the adapter (eval, bench) cannot feed a power or Doppler of 3e38 to the network."""
        a = np.asarray(points)
        if a.ndim != 2 or a.shape[1] not in ((5, 6) if self.age_feature else (5,)):
            want = "[N, 5] or [N, 6] (x y z power doppler [age])" if self.age_feature else "[N, 5] (x y z power doppler)"
            raise RollsError(f"predict: points must be {want}, got shape {a.shape}")
        if a.dtype.kind not in "iuf":
            raise RollsError(f"predict: points must be real numbers, got dtype {a.dtype}")
        with np.errstate(over="ignore", invalid="ignore"):  # float64 beyond float32 -> inf: dropped below
            a = np.ascontiguousarray(a, dtype=np.float32)
        keep = DEFAULT_LIMITS.mask(a[:, :5], origin=self._require_pose().xyz)
        if a.shape[1] > 5:
            keep &= np.isfinite(a[:, 5])
        return torch.from_numpy(a if keep.all() else a[keep]).to(self.device)

    def _dense_fast(self, planes: dict) -> torch.Tensor:
        """Logits ``[X, Z, Y]`` by the plane-projected first layer, slab by slab over x.

        Hidden features are laid out ``[x, z, h, y]``: y (the longest axis) innermost, so both
        broadcast adds and the ReLU run over contiguous rows of Y floats (with a y-innermost
        broadcast operand torch vectorises; with h innermost it loops over rows of only H),
        and each later layer is one batched ``[H_out, H] @ [H, Y]`` matmul per (x, z)."""
        head = self.model.occ_head
        pb, pf, ps = head.project_planes(planes, self.grid.shape)
        pb, pf = pb[0], pf[0]  # [X, H, Y], [Z, H, Y]
        gate = head.dense_gate(planes, self.grid.shape)  # [1, X, H, Y] (fusion: gated) or None
        if gate is None:
            ps = (ps[0] + head.first.bias)[..., None]  # [X, Z, H, 1], with the first layer's bias
        else:  # h = pb + bias + gate * (pf + ps): the bias goes with the ungated BEV term
            gate, ps, pb = gate[0], ps[0][..., None], pb + head.first.bias[:, None]
        X, H, Y = pb.shape
        Z = pf.shape[0]
        last = len(self._layers) - 1
        for x0 in range(0, X, self._slab):
            x1 = min(X, x0 + self._slab)
            n = (x1 - x0) * Z
            h = self._hidden[0][:n]  # [n, H, Y]
            hv = h.view(x1 - x0, Z, H, Y)
            torch.add(ps[x0:x1], pf[None], out=hv)
            if gate is None:
                hv.add_(pb[x0:x1, None])
            else:  # pb + gate * (ps + pf) in one pass, as the sum's add
                torch.addcmul(pb[x0:x1, None], gate[x0:x1, None], hv, out=hv)
            for i, (w, b) in enumerate(self._layers):
                h.relu_()
                dst = self._logits[x0:x1].view(n, 1, Y) if i == last else self._hidden[i + 1][:n]
                torch.matmul(w, h, out=dst)
                if i != last:
                    dst.add_(b[:, None])
                h = dst
            if self._seg is not None:  # hidden[0] still holds this slab's occupancy features
                st = self._seg.stride
                first = -x0 % st  # the slab's first row whose x index is a multiple of the stride
                if first < x1 - x0:
                    rows = self._hidden[0][:n].view(x1 - x0, Z, H, Y)[first::st, :, :, ::st]
                    i0 = (x0 + first) // st
                    self._columns[i0:i0 + rows.shape[0]] = rows.permute(0, 3, 1, 2)
        return self._logits.add_(self._layers[-1][1])  # the output bias, once for the whole grid

    def _dense_naive(self, planes: dict) -> torch.Tensor:
        if self._centres is None:
            self._centres = torch.from_numpy(self.grid.voxel_centers().reshape(1, -1, 3)).to(self.device)
        m = self.model
        return m.occ_head(planes, m.normalize(self._centres))[0]

    def _dense_logits(self, planes: dict) -> torch.Tensor:
        """Uncalibrated occupancy logits ``[X, Y, Z]`` (a view of the reused buffer in fast mode)."""
        if self.mode == "fast":
            return self._dense_fast(planes).permute(0, 2, 1)  # [X, Z, Y] -> [X, Y, Z] view
        return self._dense_naive(planes).view(*self.grid.shape)

    def logits(self, points) -> np.ndarray:
        """``points [N, 5]`` (grid frame, as :meth:`predict`) -> ``[X, Y, Z]`` float32 occupancy logits
        before calibration (what ``rolls calibrate`` fits on)."""
        pts = self._points(points)
        m = self.model
        with torch.inference_mode():
            enc = m.encoder(pts, self._batch0.new_zeros(pts.shape[0]) if pts.shape[0] else self._batch0, 1)
            if self._onnx is not None:
                return self._onnx.run(enc, self._evidence(pts))["logits"]
            planes = {p: self._backbones[p](enc[p]) for p in enc}
            logit = self._dense_logits(planes)
            if getattr(m, "evidence", None) is not None:
                m.add_evidence(logit, pts)
            return logit.cpu().numpy().copy(order="C")

    def _evidence(self, pts: torch.Tensor) -> torch.Tensor | None:
        """The radar evidence volume ``[X, Y, Z]`` of one frame's points for the onnxruntime graph
        (None for a model without the term)."""
        m = self.model
        if getattr(m, "evidence", None) is None:
            return None
        return m.evidence_volume(pts, self._batch0.new_zeros(pts.shape[0]), 1)[0]

    def finish_bev_seg(self) -> np.ndarray | None:
        """``[X, Y]`` uint8 BEV segmentation of the last ``predict(points, bev_seg=False)``
        (identical to what ``predict(points)`` returns); None when nothing is pending."""
        if self._onnx is not None:
            seg, self._pending_seg = self._pending_seg, None
            return seg
        planes, self._pending_planes = self._pending_planes, None
        if planes is None:
            return None
        with torch.inference_mode():
            return self._bev_seg(planes)

    def _bev_seg(self, planes: dict) -> np.ndarray:
        """``[X, Y]`` uint8 class ids of the BEV segmentation head. Fast mode reads the features
        pooled in :meth:`_dense_fast`; naive mode samples the occupancy features at every voxel
        centre (the reference) and pools them."""
        X, Y, Z = self.grid.shape
        if self.mode == "fast":
            Xs, Ys, _, H = self._columns.shape
            self._bev_feat = self._seg.pool_columns(self._columns.view(Xs * Ys, Z, H)).view(Xs, Ys, H)
            bev = self._bev_feat.permute(2, 0, 1)[None]  # [X', Y', H] -> [1, H, X', Y'] (channels_last)
        else:
            head = self.model.occ_head
            feats = torch.relu(head.hidden(planes, self.model.normalize(self._centres)))  # [1, XYZ, H]
            feats = feats.view(1, X, Y, Z, -1).permute(0, 1, 3, 4, 2)  # [1, X, Z, H, Y]
            bev = self._seg.pooled(feats)
        return self._seg.bev_classes(bev)[0].cpu().numpy()

    def predict(self, points, bev_seg: bool = True, reach_m: float | None = None) -> OccupancyResult:
        """``points [N, 5]`` float32 (x y z power doppler, grid frame) -> :class:`OccupancyResult`.
        Points outside the grid or with non-finite values are ignored; N may be 0.

        ``reach_m`` (the scan filled the radar's detection list,
        :func:`rolls_core.sensors.saturated_reach`): the obstacle grid's cells whose centre lies
        farther than this from the radar, and that would be published free, are -1 (with
        ``obstacle.saturated_reach``).

        ``bev_seg=False`` (a model with a BEV head) leaves ``result.bev_seg`` None and keeps what the
        head needs, so :meth:`finish_bev_seg` computes it later: the node publishes the
        OccupancyGrid first and pays for the segmentation after (the column gathering of the fast
        path stays inside this call)."""
        t0 = time.perf_counter()
        pts = self._points(points)
        m = self.model
        with torch.inference_mode():
            bidx = self._batch0.new_zeros(pts.shape[0]) if pts.shape[0] else self._batch0
            enc = m.encoder(pts, bidx, 1)
            t1 = time.perf_counter()
            if self._onnx is not None:  # the graph computes the calibration and the BEV head too
                out = self._onnx.run(enc, self._evidence(pts))
                t2 = time.perf_counter()
                occupancy, height_map, seg = out["occupancy"], out["height"], out.get("bev_seg")
                self._pending_seg = seg if not bev_seg else None
                bev_seg = seg if bev_seg else None
                t3 = time.perf_counter()
            else:
                planes = {p: self._backbones[p](enc[p]) for p in enc}
                height = (m.height2(planes["bev"])[0] + float(self.grid.height_origin)  # above the origin -> grid z
                          if self.height_source == "head" else None)
                t2 = time.perf_counter()
                logit = self._dense_logits(planes)
                if getattr(m, "evidence", None) is not None:  # the returns' own voxels, before the calibration
                    m.add_evidence(logit, pts)
                if self._calibrated:  # every published probability (grid, 3D cloud) derives from this one
                    logit = logit.div_(self.temperature).add_(self.bias)
                prob = logit.sigmoid_()
                occupancy = prob.cpu().numpy().copy(order="C")  # always a fresh array: buffers are reused
                height_map = height.cpu().numpy().astype(np.float32, copy=True) if height is not None else None
                t3 = time.perf_counter()
                self._pending_planes = None
                if self.has_bev_seg and not bev_seg:
                    self._pending_planes = planes
                bev_seg = self._bev_seg(planes) if self.has_bev_seg and bev_seg else None
        t3s = time.perf_counter()
        ground, source = band_ground(self.grid, self.obstacle, occupancy, self.visible, self.mount_ground_z,
                                     self.radar_pose.xyz[:2])
        obstacle = band_grid(self.grid, self.obstacle, occupancy, self.visible, ground, pts.cpu().numpy(),
                             self.radar_pose.xyz[:2])
        if reach_m is not None and self.obstacle.saturated_reach:  # a full list: silence far out is not free
            obstacle[(self.cell_range() > reach_m) & (obstacle >= 0) & (obstacle < FREE_BELOW)] = -1
        ground_map = ground if source == "terrain" else None
        if ground_map is not None:
            ground = float(self.mount_ground_z)
        if self.height_source == "occupancy":
            floor = ground_map if ground_map is not None else ground if ground is not None else self.mount_ground_z
            height_map = occupancy_height(occupancy, self.grid, self.grid.z_range[0] if floor is None else floor)
        t4 = time.perf_counter()
        ms = lambda a, b: (b - a) * 1e3  # noqa: E731
        timings = {"encode": ms(t0, t1), "backbone": ms(t1, t2), "occupancy": ms(t2, t3),
                   "obstacle": ms(t3s, t4), "total": ms(t0, t4)}
        if bev_seg is not None:
            timings["bev_seg"] = ms(t3, t3s)  # the U-Net; fast mode pools inside "occupancy"
        return OccupancyResult(occupancy=occupancy, obstacle_grid=obstacle, height_map=height_map,
                               visible=self.visible.copy(), bev_seg=bev_seg, ground_z=ground,
                               ground_source=source, ground_map=ground_map, timings=timings,
                               reach_m=reach_m if self.obstacle.saturated_reach else None)
