"""The methods of the paper's tables, the one that needs no learning (``raw_radar``), and the
reference rows every table carries.

:data:`METHODS` is the registry ``rolls eval`` walks, in the paper's row order. Learned methods
are configurations of the one training loop (``rolls train --config <train_config>``) and are
evaluated through a checkpoint; ``raw_radar`` computes its occupancy directly from the points.

:data:`REFERENCES` are the rows that need no learning (:func:`reference_prediction`), each with
the height map it publishes (the ground: the mounting ground ``NavScene.ground_z``, flat in the
grid frame, as the node's obstacle band takes it):

- ``all_occupied``: every voxel; height the grid top ``z_max``;
- ``ground_prior``: the flat ground slab, the voxel layer whose z interval holds the ground,
  and nothing else; height the ground's z;
- ``raw_radar``: the radar points rasterized; height ``max(ground, highest radar point z)``;
- ``raw_radar_smear``: the raw radar with the sensor's elevation uncertainty smeared from the
  radar's position (:func:`smear_deg`), plus the ground slab; height as ``raw_radar``.

Each learned model also gets ``<model>_no_input``: its own output on an empty scan.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import RollsError
from ..grid import GridSpec


def raw_radar_occupancy(points, grid: GridSpec, elevation_smear_deg: float = 0.0,
                        sensor_origin=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Radar points rasterized into the voxel grid, with no learning.

    A voxel is 1.0 where a radar point falls and 0.0 elsewhere, as a geometric costmap layer
    (nav2's voxel layer) marks the voxel of each return. Power and doppler are ignored. With
    ``elevation_smear_deg > 0`` each return also marks its column from ``z - r tan(a)`` to
    ``z + r tan(a)`` (``r`` the horizontal range from ``sensor_origin``), the vertical extent
    of a detection whose elevation is only known to within ``a`` degrees; points whose xy lies
    in the grid then count even if their z lies just outside it. The default is no smear: the
    plain costmap behaviour, and what the benchmark's ``raw_radar`` row uses.

    Args:
        points: ``[N, >=3]`` radar points in the grid frame (m), columns x y z [power doppler].
            Non-finite rows are dropped.
        grid: the voxel grid.
        elevation_smear_deg: half-angle of the vertical smear, degrees, in [0, 45].
        sensor_origin: ``[3]`` radar position in the grid frame (m), used only by the smear.

    Returns:
        ``[X, Y, Z]`` float32 occupancy in {0, 1}.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 3:
        raise RollsError(f"raw_radar: expected [N, >=3] radar points, got shape {p.shape}")
    if not 0.0 <= elevation_smear_deg <= 45.0:
        raise RollsError(f"raw_radar: elevation_smear_deg must be in [0, 45], got {elevation_smear_deg!r}")
    o = np.asarray(sensor_origin, dtype=np.float64).reshape(-1)
    if o.shape != (3,):
        raise RollsError(f"raw_radar: sensor_origin must be 3 numbers, got {sensor_origin!r}")
    p = p[np.isfinite(p[:, :3]).all(axis=1), :3]
    X, Y, Z = grid.shape
    occ = np.zeros(grid.shape, dtype=np.float32)
    idx = grid.point_to_index(p)
    in_xy = (idx[:, 0] >= 0) & (idx[:, 0] < X) & (idx[:, 1] >= 0) & (idx[:, 1] < Y)
    p, idx = p[in_xy], idx[in_xy]
    half = np.hypot(p[:, 0] - o[0], p[:, 1] - o[1]) * math.tan(math.radians(elevation_smear_deg))
    z0, vz = grid.z_range[0], grid.voxel_size[2]
    k_lo = np.floor((p[:, 2] - half - z0) / vz).astype(np.int64)
    k_hi = np.floor((p[:, 2] + half - z0) / vz).astype(np.int64)
    keep = (k_hi >= 0) & (k_lo < Z)
    k_lo, k_hi, idx = np.clip(k_lo[keep], 0, Z - 1), np.clip(k_hi[keep], 0, Z - 1), idx[keep]
    # Mark every layer k_lo..k_hi of each point's column: a [N, Z] interval mask, no loops.
    layers = np.arange(Z)
    col = (layers >= k_lo[:, None]) & (layers <= k_hi[:, None])
    point, layer = np.nonzero(col)
    occ.reshape(X * Y, Z)[idx[point, 0] * Y + idx[point, 1], layer] = 1.0
    return occ


@dataclass(frozen=True)
class Method:
    """One row of the paper's tables.

    Attributes:
        name: the id used in configs, ``metrics.json`` and the CLI (``also_r``).
        label: the row name as the paper prints it (``ALSO-R``).
        input: the sensor the method sees at inference, ``"radar"`` or ``"lidar"``.
        train_config: the training config of a learned method (a config of the one loop), or
            None for a method without learning.
        occupancy: for a method without learning, ``(points [N, 5] grid frame, grid) ->
            [X, Y, Z] float32`` occupancy; None for learned methods (they go through a checkpoint).
        description: one line for reports.
    """

    name: str
    label: str
    input: str
    train_config: str | None
    description: str
    occupancy: Callable[[np.ndarray, GridSpec], np.ndarray] | None = None

    @property
    def learned(self) -> bool:
        return self.occupancy is None


# The paper's row order: LiDAR references, radar-adapted baselines, raw radar, ours.
METHODS: dict[str, Method] = {m.name: m for m in (
    Method("also_l", "ALSO-L", "lidar", "params/train_also_l.yaml",
           "ALSO-style self-supervised occupancy (queries around surface points), LiDAR input"),
    Method("uno_l", "UnO-L", "lidar", "params/train_uno_l.yaml",
           "UnO-style occupancy field from samples along LiDAR rays, LiDAR input"),
    Method("also_r", "ALSO-R", "radar", "params/train_also_r.yaml",
           "ALSO-style self-supervised occupancy, radar input"),
    Method("uno_r", "UnO-R", "radar", "params/train_uno_r.yaml",
           "UnO-style occupancy field from LiDAR ray samples, radar input"),
    Method("raw_radar", "Raw radar", "radar", None,
           "radar points rasterized into the voxel grid, no learning (a geometric costmap layer)",
           occupancy=raw_radar_occupancy),
    Method("rolls_stage1", "Ours-stage1", "radar", "params/train_stage1.yaml",
           "4D-ROLLS stage 1: occupancy queries + LiDAR height maps"),
    Method("rolls_stage2", "Ours-stage2", "radar", "params/train_stage2.yaml",
           "4D-ROLLS stage 2: stage 1 fine-tuned to the LiDAR teacher"),
)}


# name -> (label, input, description); rows whose output does not depend on the frame's points have input "none"
REFERENCES: dict[str, tuple[str, str, str]] = {
    "all_occupied": ("All occupied", "none", "every voxel occupied (p = 1), no learning"),
    "ground_prior": ("Ground prior", "none", "the flat ground slab at the mounting height and nothing else"),
    "raw_radar": ("Raw radar", "radar", METHODS["raw_radar"].description),
    "raw_radar_smear": ("Raw radar + smear", "radar",
                        "raw radar with the sensor's elevation uncertainty smeared, plus the ground slab "
                        "(what a costmap would do with the points)"),
}
NO_INPUT = "_no_input"  # suffix of a learned model's row on an empty scan
# raw_radar_smear's half-angle in elevation sigmas: 2 sigma (~95% of the detections' true elevations)
# scored the best observed IoU and BEV obstacle F1 of 0-10 degrees on simulated worlds (docs/readme/eval.md)
SMEAR_SIGMAS = 2.0


def smear_deg(sensor) -> float:
    """The ``raw_radar_smear`` row's elevation half-angle (degrees) for a
    :class:`~rolls_core.sensors.SensorPreset`: :data:`SMEAR_SIGMAS` x its ``elevation_sigma_deg``,
    at most 45."""
    return min(45.0, SMEAR_SIGMAS * float(sensor.elevation_sigma_deg))


def reference_prediction(name: str, points, grid: GridSpec, scene, elevation_smear_deg: float | None = None):
    """The :class:`~rolls_core.eval.navigation.Prediction` (occupancy and height map; the
    obstacle grid is left to the band) of the reference row ``name`` (:data:`REFERENCES`) on
    ``points [N, >=3]`` (grid frame) in ``scene`` (a :class:`~rolls_core.eval.navigation.NavScene`);
    ``elevation_smear_deg``: ``raw_radar_smear``'s half-angle (default :func:`smear_deg` of the
    simulator's ``sim`` sensor preset)."""
    from .navigation import Prediction, ground_slab, radar_height

    g = scene.ground_z  # the mounting ground, flat: what the node knows
    if name == "all_occupied":
        return Prediction(np.ones(grid.shape, np.float32), None,
                          np.full(grid.bev_shape, grid.z_range[1], np.float32))
    if name == "ground_prior":
        return Prediction(ground_slab(grid, g), None, np.full(grid.bev_shape, g, np.float32))
    if name == "raw_radar":
        return Prediction(raw_radar_occupancy(points, grid), None, radar_height(points, grid, g))
    if name == "raw_radar_smear":
        if elevation_smear_deg is None:
            from ..sensors import load_sensor

            elevation_smear_deg = smear_deg(load_sensor("sim"))
        occ = np.maximum(raw_radar_occupancy(points, grid, elevation_smear_deg, scene.radar_xyz), ground_slab(grid, g))
        return Prediction(occ, None, radar_height(points, grid, g))
    raise RollsError(f"unknown reference row {name!r}; known: {', '.join(REFERENCES)}")


def get_method(name: str) -> Method:
    """The registered :class:`Method` called ``name``; RollsError naming the known ones otherwise."""
    try:
        return METHODS[name]
    except KeyError:
        raise RollsError(f"unknown method {name!r}; known: {', '.join(METHODS)}") from None
