"""Radar -> LiDAR extrinsics of a bag: from ``/tf_static`` (composing chains) or from the config.

Rotations, transforms and the static-transform tree live in :mod:`rolls_core.geometry`.
"""
from __future__ import annotations

from typing import Iterable

import numpy as np

from ..errors import RollsError
from ..geometry import StaticTransforms, from_xyz_rpy


def resolve_extrinsic(tf: StaticTransforms, radar_frame: str, lidar_frame: str,
                      config_xyz_rpy: Iterable[float] | None, source: str = "auto",
                      where: str = "bag") -> tuple[np.ndarray, str]:
    """``(T_lidar_radar, how)`` with ``how`` = ``"tf_static"`` or ``"config"``.

    ``source``: ``auto`` tries the bag's /tf_static first, then the config. Raises
    :class:`RollsError` naming both frames when neither gives the transform.
    """
    if source in ("auto", "tf_static"):
        t = tf.lookup(lidar_frame, radar_frame)
        if t is not None:
            return t, "tf_static"
    if source in ("auto", "config") and config_xyz_rpy is not None:
        return from_xyz_rpy(list(config_xyz_rpy)), "config"
    known = ", ".join(tf.frames) or "none"
    raise RollsError(
        f"{where}: no extrinsic from radar frame {radar_frame!r} to LiDAR frame {lidar_frame!r}: "
        f"/tf_static does not connect them (frames in the bag's /tf_static: {known}) and the config "
        "has no data.radar_to_lidar [x, y, z, roll, pitch, yaw]")
