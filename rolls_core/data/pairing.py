"""Pairing radar scans with LiDAR scans by nearest header stamp (vectorized)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Pairing:
    """Result of :func:`pair_by_stamp`.

    Attributes:
        lidar_index: ``[R]`` int64 index into the LiDAR stamps of each radar scan's partner,
            -1 when none lies within the tolerance.
        offset_ns: ``[R]`` int64 LiDAR stamp - radar stamp (0 where unpaired).
    """

    lidar_index: np.ndarray
    offset_ns: np.ndarray

    @property
    def paired(self) -> np.ndarray:
        """``[R]`` bool: the radar scan has a partner."""
        return self.lidar_index >= 0

    @property
    def unpaired(self) -> int:
        return int(np.count_nonzero(self.lidar_index < 0))


def pair_by_stamp(radar_ns: np.ndarray, lidar_ns: np.ndarray, tolerance_s: float = 0.05) -> Pairing:
    """Each radar scan -> the LiDAR scan nearest in time, if within ``tolerance_s`` (inclusive).

    Args:
        radar_ns: ``[R]`` radar header stamps (int ns, any order).
        lidar_ns: ``[L]`` LiDAR header stamps (int ns, any order).
    One LiDAR scan may serve several radar scans (radar faster than LiDAR); ties go to the
    earlier LiDAR scan.
    """
    radar_ns = np.asarray(radar_ns, dtype=np.int64).reshape(-1)
    lidar_ns = np.asarray(lidar_ns, dtype=np.int64).reshape(-1)
    none = np.full(radar_ns.size, -1, np.int64)
    if lidar_ns.size == 0 or radar_ns.size == 0:
        return Pairing(none, np.zeros(radar_ns.size, np.int64))
    order = np.argsort(lidar_ns, kind="stable")
    sorted_ns = lidar_ns[order]
    right = np.clip(np.searchsorted(sorted_ns, radar_ns, side="left"), 0, sorted_ns.size - 1)
    left = np.clip(right - 1, 0, sorted_ns.size - 1)
    d_left = np.abs(radar_ns - sorted_ns[left])
    d_right = np.abs(sorted_ns[right] - radar_ns)
    best = np.where(d_left <= d_right, left, right)
    offset = sorted_ns[best] - radar_ns
    ok = np.abs(offset) <= int(round(tolerance_s * 1e9))
    return Pairing(np.where(ok, order[best], -1), np.where(ok, offset, 0))
