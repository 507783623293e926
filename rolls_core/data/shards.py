"""On-disk layout of the label cache: shards of frames, one ``.npy`` per field.

A cache directory holds ``manifest.json`` and shard directories ``shards/<name>/``. Each shard
stores N frames of one bag as plain ``.npy`` files so a Dataset can ``np.load(mmap_mode="r")``
them and slice one frame without reading the rest (fast random access, cheap to split across
DDP ranks or DataLoader workers):

| file | shape / dtype | content |
|---|---|---|
| ``radar.npy`` / ``radar_offsets.npy`` | ``[sum P, 5]`` f32 / ``[N+1]`` i64 | radar points in the grid, grid frame |
| ``lidar.npy`` / ``lidar_offsets.npy`` | ``[sum L, 5]`` f16 or f32 / ``[N+1]`` i64 | LiDAR points in the grid (x y z intensity 0) |
| ``queries.npy`` | ``[N, Q, 3]`` f32 | occupancy queries, grid frame |
| ``query_labels.npy`` | ``[N, Q]`` u8 | 1 occupied, 0 empty |
| ``height_map.npy`` / ``height_valid.npy`` | ``[N, X, Y]`` f32 / bool | LiDAR max z above z_min |
| ``radar_mask.npy`` | ``[N, X, Y]`` bool | cells holding radar points |
| ``lidar_origin.npy`` | ``[N, 3]`` f32 | LiDAR position, grid frame |
| ``stamps.npy`` | ``[N, 2]`` i64 | radar and LiDAR header stamps (ns) |
| ``occ_gt.npy``, ``bev_labels.npy`` | ``[N, X, Y, Z]`` / ``[N, X, Y]`` u8 | simulator ground truth (optional) |
| ``ray_labels.npy`` | ``[N, X, Y, Z]`` u8 | LiDAR ray labels: 0 free, 1 occupied, 255 unknown (``labels.rays``) |
| ``odom_pose`` / ``odom_twist`` | ``[N, 4, 4]`` / ``[N, 6]`` f64 | ``T_odom_grid`` at the radar stamp and the grid frame's twist (m/s, rad/s, its own axes); NaN without odometry (optional) |
| ``frame_ids.json`` | list[str] | ``"<bag stem>:<radar index>"`` |
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..atomic import atomic_file
from ..errors import RollsError

RAGGED = ("radar", "lidar")
FIXED = ("queries", "query_labels", "height_map", "height_valid", "radar_mask", "lidar_origin", "stamps")
# ray_labels, odom_pose, odom_twist: absent from caches built before they existed
OPTIONAL = ("occ_gt", "bev_labels", "ray_labels", "odom_pose", "odom_twist")


def _save(path: Path, array: np.ndarray) -> None:
    with atomic_file(path) as f:
        np.save(f, array)


def write_shard(directory: Path, frames: list[dict]) -> dict:
    """Write ``frames`` (dicts with the fields above, ``frame_id`` a str) as one shard.

    Returns the shard's manifest entry ``{"name", "frames", "radar_points", "lidar_points"}``.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=False)
    for key in RAGGED:
        arrays = [f[key] for f in frames]
        offsets = np.zeros(len(arrays) + 1, dtype=np.int64)
        offsets[1:] = np.cumsum([a.shape[0] for a in arrays])
        _save(directory / f"{key}.npy", np.concatenate(arrays) if arrays else np.zeros((0, 5), np.float32))
        _save(directory / f"{key}_offsets.npy", offsets)
    for key in FIXED:
        _save(directory / f"{key}.npy", np.stack([f[key] for f in frames]))
    for key in OPTIONAL:
        have = [key in f and f[key] is not None for f in frames]
        if all(have):
            _save(directory / f"{key}.npy", np.stack([f[key] for f in frames]))
    (directory / "frame_ids.json").write_text(json.dumps([f["frame_id"] for f in frames]))
    return {"name": directory.name, "frames": len(frames),
            "radar_points": int(sum(f["radar"].shape[0] for f in frames)),
            "lidar_points": int(sum(f["lidar"].shape[0] for f in frames))}


class ShardReader:
    """Memory-mapped view of one shard; ``frame(i)`` returns numpy arrays of frame ``i``."""

    def __init__(self, directory: Path):
        self.directory = Path(directory)
        try:
            self.arrays = {p.stem: np.load(p, mmap_mode="r") for p in self.directory.glob("*.npy")}
            self.frame_ids = json.loads((self.directory / "frame_ids.json").read_text())
        except (OSError, ValueError) as exc:
            raise RollsError(f"{self.directory}: unreadable cache shard ({exc}); rebuild with `rolls labels`") from exc
        missing = [k for k in RAGGED + FIXED if k not in self.arrays]
        if missing:
            raise RollsError(f"{self.directory}: cache shard lacks {missing}; rebuild with `rolls labels`")

    def __len__(self) -> int:
        return len(self.frame_ids)

    def frame(self, i: int) -> dict:
        out = {"frame_id": self.frame_ids[i]}
        for key in RAGGED:
            off = self.arrays[f"{key}_offsets"]
            out[key] = np.array(self.arrays[key][off[i]:off[i + 1]], dtype=np.float32)  # a copy: writable, detached from the memmap
        for key in FIXED + OPTIONAL:
            if key in self.arrays:
                out[key] = np.array(self.arrays[key][i])
        return out
