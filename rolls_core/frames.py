"""Frame conventions of the grid and the radar mount (no torch here: the node's parameters use it).

The grid frame of a ground-aligned :class:`~rolls_core.grid.GridSpec` is the robot's base frame
(REP 105 ``base_footprint``: x forward, y left, z up, z = 0 on the ground under the robot), so
the radar's mounting pose in it is the URDF's base -> radar transform. A legacy grid's frame is
a sensor frame (the training LiDAR's); its pose in the base frame, ``T_base_grid``, converts
between the two (:func:`grid_pose_in_base`).
"""
from __future__ import annotations

import math

import numpy as np

from .errors import RollsError
from .geometry import from_xyz_rpy, to_xyz_rpy
from .grid import GridSpec

# The simulator's radar mount in its base frame (rolls_core/sim/config.py radar_extrinsic: xyz m,
# roll pitch yaw -0.3 -1.5 0.8 deg, here in rad): the default radar pose of the Predictor and the node.
DEFAULT_RADAR_MOUNT = ((3.6, 0.15, 0.7), tuple(math.radians(a) for a in (-0.3, -1.5, 0.8)))
# ObstacleConfig.ground_estimate: what the band stands on (rolls_core.inference module docstring)
GROUND_ESTIMATES = ("auto", "on", "off", "terrain")
# ObstacleConfig.occlusion: what a would-be free cell behind a published obstacle becomes
OCCLUSIONS = ("unknown", "off")


def grid_pose_in_base(grid: GridSpec, record: dict | None, given: dict | None = None,
                      where: str = "checkpoint") -> np.ndarray | None:
    """``T_base_grid`` (4x4 float64): the pose of ``grid``'s frame in the ground-aligned base frame.
    Identity for a ground-aligned grid (its frame is the base frame; ``record`` / ``given`` are not
    needed there and ignored). For a legacy grid: the checkpoint's ``record`` (``{"xyz": [3] m,
    "rpy": [3] rad}``), else ``given`` (same layout; a ``given`` that differs from a record is
    refused), else None (the base-frame radar pose cannot be converted)."""
    if grid.ground_aligned:
        return np.eye(4)
    poses = {}
    for name, rec in ((f"{where} inference.grid_in_base", record), ("legacy.grid_in_base", given)):
        if rec is None:
            continue
        try:
            xyz, rpy = np.asarray(rec["xyz"], np.float64).reshape(-1), np.asarray(rec["rpy"], np.float64).reshape(-1)
        except (KeyError, TypeError, ValueError) as exc:
            raise RollsError(f"{name}: need {{xyz: [3] m, rpy: [3] rad}}, got {rec!r}") from exc
        if xyz.shape != (3,) or rpy.shape != (3,) or not (np.isfinite(xyz).all() and np.isfinite(rpy).all()):
            raise RollsError(f"{name}: need 3 finite xyz (m) and 3 finite rpy (rad), got {rec!r}")
        poses[name] = from_xyz_rpy([*xyz, *rpy])
    if len(poses) == 2:
        (a, ta), (b, tb) = poses.items()
        if not np.allclose(ta, tb, rtol=0.0, atol=1e-6):
            raise RollsError(f"{b} {to_xyz_rpy(tb)} differs from the {a} {to_xyz_rpy(ta)} of the model's own "
                             f"grid frame {grid.frame_id!r}; leave {b} empty")
    return next(iter(poses.values()), None)


def ground_plane_z(t_base_grid: np.ndarray, xy) -> np.ndarray:
    """Grid-frame z of the base frame's ground plane (base z = 0) above grid-frame ``xy [..., 2]``
    (m), for the grid pose ``t_base_grid`` (4x4): ``z = -(r20 x + r21 y + t2) / r22``."""
    t = np.asarray(t_base_grid, np.float64)
    xy = np.asarray(xy, np.float64)
    return -(t[2, 0] * xy[..., 0] + t[2, 1] * xy[..., 1] + t[2, 3]) / t[2, 2]
