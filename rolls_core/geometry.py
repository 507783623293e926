"""Rotations, rigid poses and the static-transform tree: the project's one home for them.

Conventions (REP 103): right-handed, x forward, y left, z up; roll, pitch, yaw are fixed-axis
angles in radians with ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (tf2's ``setRPY``); quaternions are
``(x, y, z, w)``. Transforms are 4x4 float64 homogeneous matrices ``T_a_b`` mapping points in
frame b to frame a: ``p_a = T_a_b @ p_b``; a tf ``TransformStamped`` with parent
``header.frame_id = a`` and ``child_frame_id = b`` is exactly ``T_a_b``.
"""
from __future__ import annotations

import math
from collections import deque
from typing import Sequence

import numpy as np


def rpy_to_matrix(rpy: Sequence[float]) -> np.ndarray:
    """``[3, 3]`` float64 rotation of ``(roll, pitch, yaw)`` (rad): ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def matrix_to_rpy(rotation: np.ndarray) -> list[float]:
    """``[roll, pitch, yaw]`` (rad) of a ``[3, 3]`` rotation, the inverse of :func:`rpy_to_matrix`
    (pitch in [-pi/2, pi/2])."""
    r = np.asarray(rotation, dtype=np.float64)
    pitch = -math.asin(max(-1.0, min(1.0, float(r[2, 0]))))
    return [math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])]


def quaternion_to_matrix(q: Sequence[float]) -> np.ndarray:
    """``[3, 3]`` rotation of the quaternion ``(x, y, z, w)`` (normalised first)."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def quaternion_from_matrix(r: np.ndarray) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` unit quaternion of rotation matrix ``r [3, 3]`` (w >= 0)."""
    m = np.asarray(r, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    else:
        i = int(np.argmax([m[0, 0], m[1, 1], m[2, 2]]))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (m[j, i] + m[i, j]) / s
        v[k] = (m[k, i] + m[i, k]) / s
        q = (v[0], v[1], v[2], (m[k, j] - m[j, k]) / s)
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    return tuple(float(v) for v in (q if q[3] >= 0 else -q))


def make_transform(translation: Sequence[float], rotation: np.ndarray) -> np.ndarray:
    """4x4 ``T`` from a translation (m) and a ``[3, 3]`` rotation."""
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
    return make_transform((x, y, z), rpy_to_matrix((r, p, yw)))


def to_xyz_rpy(t: np.ndarray) -> tuple[list[float], list[float]]:
    """``(xyz [3] m, rpy [3] rad)`` of a 4x4 transform: the numbers a URDF or a node parameter holds."""
    return [float(v) for v in t[:3, 3]], matrix_to_rpy(t[:3, :3])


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
                     make_transform((tr.x, tr.y, tr.z), quaternion_to_matrix((rot.x, rot.y, rot.z, rot.w))))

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
