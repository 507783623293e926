"""Radar -> LiDAR extrinsics from ``/tf_static`` (composing chains) or from the config.

Transforms are 4x4 float64 homogeneous matrices ``T_a_b`` mapping points in frame b to frame
a: ``p_a = T_a_b @ p_b``. A tf message's ``TransformStamped`` with parent
``header.frame_id = a`` and ``child_frame_id = b`` is exactly ``T_a_b``.
"""
from __future__ import annotations

from collections import deque
from typing import Iterable, Sequence

import numpy as np

from ..errors import RollsError


def quat_to_matrix(q: Sequence[float]) -> np.ndarray:
    """``[3, 3]`` rotation of the quaternion ``(x, y, z, w)`` (normalized first)."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """``[3, 3]`` R = Rz(yaw) Ry(pitch) Rx(roll) (fixed-axis roll, pitch, yaw as in ROS)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def make_transform(translation: Sequence[float], rotation: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = np.asarray(translation, dtype=np.float64)
    return t


def invert(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (R^T, -R^T t)."""
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


def from_xyz_rpy(values: Sequence[float]) -> np.ndarray:
    """``[x, y, z, roll, pitch, yaw]`` (m, rad) -> 4x4."""
    x, y, z, r, p, yw = (float(v) for v in values)
    return make_transform((x, y, z), rpy_to_matrix(r, p, yw))


def transform_points(points: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Apply ``t`` to the xyz of ``points [N, >=3]``; other columns (power, Doppler: what the
    radar measured) are kept. Returns float32."""
    out = np.array(points, dtype=np.float32, copy=True)
    xyz = points[:, :3].astype(np.float64)
    out[:, :3] = xyz @ t[:3, :3].T + t[:3, 3]
    return out


class StaticTransforms:
    """A graph of static transforms (edges both ways) that composes chains between frames."""

    def __init__(self) -> None:
        self.edges: dict[str, dict[str, np.ndarray]] = {}

    def add(self, parent: str, child: str, t_parent_child: np.ndarray) -> None:
        parent, child = parent.lstrip("/"), child.lstrip("/")  # ROS 1 frames often carry a leading '/'
        self.edges.setdefault(parent, {})[child] = t_parent_child
        self.edges.setdefault(child, {})[parent] = invert(t_parent_child)

    def add_tf_message(self, msg) -> None:
        """Add every ``geometry_msgs/TransformStamped`` of a ``tf2_msgs/TFMessage``."""
        for ts in msg.transforms:
            tr, rot = ts.transform.translation, ts.transform.rotation
            self.add(ts.header.frame_id, ts.child_frame_id,
                     make_transform((tr.x, tr.y, tr.z), quat_to_matrix((rot.x, rot.y, rot.z, rot.w))))

    @property
    def frames(self) -> list[str]:
        return sorted(self.edges)

    def lookup(self, target: str, source: str) -> np.ndarray | None:
        """``T_target_source`` (4x4), composed along the shortest chain; None when unconnected."""
        target, source = target.lstrip("/"), source.lstrip("/")
        if target == source:
            return np.eye(4)
        # BFS from target: T_target_x accumulates along the path target -> ... -> x
        seen = {target: np.eye(4)}
        queue = deque([target])
        while queue:
            a = queue.popleft()
            for b, t_ab in self.edges.get(a, {}).items():
                if b not in seen:
                    seen[b] = seen[a] @ t_ab
                    if b == source:
                        return seen[b]
                    queue.append(b)
        return None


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
