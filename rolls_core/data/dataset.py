"""PyTorch Dataset over a label cache, the batch collate function, augmentation, splits.

A sample is one paired radar/LiDAR frame; :func:`collate` turns a list of samples into the
training batch dict of ``docs/contracts.md`` (``radar_points [P, 5]`` + ``radar_batch_idx [P]``,
``queries [B, Q, 3]``, ``height_map [B, X, Y]``, ...). Everything is in the grid frame.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..config import from_dict
from ..errors import RollsError
from ..grid import GridSpec
from ..labels import QueryConfig, height_map, occupancy_queries, radar_mask
from ..labels.rays import RAY_UNKNOWN
from ..labels.semantic import UNKNOWN
from .shards import ShardReader
from .temporal import TemporalConfig, check_cache, stack_scans


@dataclass
class AugmentConfig:
    """Training-time augmentation, applied identically to radar, LiDAR, queries and maps.

    Attributes:
        mirror_y_prob: probability of mirroring the frame in y (y -> -y, BEV maps flipped
            along Y). Only exact when the grid is symmetric in y; otherwise refused.
        yaw_max_deg: yaw rotation about the LiDAR origin drawn from U(-a, a) degrees. Points
            and queries are rotated exactly; the height map is recomputed from the rotated
            cached LiDAR points, the radar mask from the rotated radar points, and ground-truth
            voxels are resampled nearest-neighbour (unknown, 254, stays unknown; cells from
            outside the grid are 0, or unknown where the GT has unknown cells). Points leaving the grid are dropped,
            queries leaving it are replaced by copies of the remaining ones (Q stays fixed).
        radar_dropout: each radar point is dropped with this probability (mask recomputed).
        keep_min: radar density randomisation: each frame draws a kept fraction k log-uniform in
            [keep_min, 1] and keeps each radar point with probability k (a sparse sensor's ~5% of
            the points is ``0.05``); 1 turns it off.
        power_offset_db: a per-frame offset drawn from U(-a, a) dB added to the radar power
            (column 3); 0 turns it off.
        elevation_noise_deg: per-point elevation noise about the radar: each frame draws a sigma
            in U(0, a) degrees, each point's elevation seen from the radar (its bag's
            ``T_grid_radar`` in the cache manifest; the LiDAR origin for a cache without it)
            moves by N(0, sigma), its range and azimuth kept; 0 turns it off.
        The three radar randomisations run first, in the cached (unmirrored, unrotated) frame;
        points they move out of the grid are dropped.
    """

    mirror_y_prob: float = 0.5
    yaw_max_deg: float = 5.0
    radar_dropout: float = 0.1
    keep_min: float = 1.0
    power_offset_db: float = 0.0
    elevation_noise_deg: float = 0.0

    def validate(self) -> None:
        if not 0.0 <= self.mirror_y_prob <= 1.0:
            raise RollsError(f"augment.mirror_y_prob must be in [0, 1], got {self.mirror_y_prob}")
        if not 0.0 <= self.yaw_max_deg <= 45.0:
            raise RollsError(f"augment.yaw_max_deg must be in [0, 45], got {self.yaw_max_deg}")
        if not 0.0 <= self.radar_dropout < 1.0:
            raise RollsError(f"augment.radar_dropout must be in [0, 1), got {self.radar_dropout}")
        if not 0.0 < self.keep_min <= 1.0:
            raise RollsError(f"augment.keep_min must be in (0, 1], got {self.keep_min}")
        if not 0.0 <= self.power_offset_db <= 40.0:
            raise RollsError(f"augment.power_offset_db must be in [0, 40] dB, got {self.power_offset_db}")
        if not 0.0 <= self.elevation_noise_deg <= 30.0:
            raise RollsError(f"augment.elevation_noise_deg must be in [0, 30] degrees, got {self.elevation_noise_deg}")


def load_manifest(cache: str | Path) -> dict:
    """The cache's ``manifest.json`` as a dict; ``RollsError`` when there is no usable cache."""
    path = Path(cache) / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise RollsError(f"{cache}: not a label cache (no manifest.json); build one with `rolls labels`") from exc
    except (OSError, ValueError) as exc:
        raise RollsError(f"{path}: unreadable manifest ({exc})") from exc
    if "shards" not in manifest or "grid" not in manifest:
        raise RollsError(f"{path}: manifest lacks shards/grid; rebuild with `rolls labels`")
    return manifest


def mirror_y(sample: dict) -> dict:
    """Mirror a sample in y (grid must be y-symmetric): y -> -y for points, queries and origin;
    BEV / voxel maps flipped along their Y axis. Doppler (radial speed) is unchanged."""
    out = dict(sample)
    for key in ("radar", "lidar", "queries"):
        a = sample[key].copy()
        a[:, 1] = -a[:, 1]
        out[key] = a
    o = sample["lidar_origin"].copy()
    o[1] = -o[1]
    out["lidar_origin"] = o
    for key in ("height_map", "height_valid", "radar_mask", "occ_gt", "bev_labels", "ray_labels"):
        if key in sample:
            out[key] = np.ascontiguousarray(sample[key][:, ::-1])
    return out


def _rotate_xy(a: np.ndarray, c: np.ndarray, cos: float, sin: float) -> np.ndarray:
    out = a.copy()
    cx, cy = float(c[0]), float(c[1])  # Python floats keep float32 points float32 (NEP 50)
    x, y = a[:, 0] - cx, a[:, 1] - cy
    out[:, 0] = cx + cos * x - sin * y
    out[:, 1] = cy + sin * x + cos * y
    return out


def rotate_yaw(sample: dict, angle: float, grid: GridSpec, rng: np.random.Generator) -> dict:
    """Rotate a sample by ``angle`` radians about the vertical axis through its LiDAR origin."""
    c = sample["lidar_origin"].astype(np.float64)
    cos, sin = math.cos(angle), math.sin(angle)
    out = dict(sample)
    for key in ("radar", "lidar"):
        p = _rotate_xy(sample[key], c, cos, sin)
        out[key] = p[grid.in_bounds(p)]
    q = _rotate_xy(sample["queries"], c, cos, sin)
    inside = np.flatnonzero(grid.in_bounds(q))
    if inside.size == 0:
        return sample  # nothing left to supervise: keep the frame unrotated
    if inside.size < q.shape[0]:  # keep Q fixed so the batch stacks
        inside = np.concatenate([inside, rng.choice(inside, q.shape[0] - inside.size)])
    out["queries"] = q[inside]
    out["query_labels"] = sample["query_labels"][inside]
    out["height_map"], out["height_valid"] = height_map(out["lidar"], grid)
    if any(k in sample for k in ("occ_gt", "bev_labels", "ray_labels")):
        # Nearest-neighbour resampling: the source cell of each target cell is its centre rotated back.
        nx, ny = grid.bev_shape
        ij = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"), -1).reshape(-1, 2)
        src = _rotate_xy(grid.cell_to_center(ij), c, cos, -sin)
        sij = np.floor((src - grid.lower[:2]) / grid.voxel[:2]).astype(np.int64)
        ok = (sij[:, 0] >= 0) & (sij[:, 0] < nx) & (sij[:, 1] >= 0) & (sij[:, 1] < ny)
        for key in ("occ_gt", "bev_labels"):
            if key in sample:
                m = sample[key]
                # cells rotated in from outside the grid: free for complete (simulator) GT, unknown
                # for GT that has unknown cells (LiDAR labels), which then also survive the resampling
                res = np.full_like(m, UNKNOWN if (m == UNKNOWN).any() else 0).reshape(nx * ny, *m.shape[2:])
                res[ok] = m[sij[ok, 0], sij[ok, 1]]
                out[key] = res.reshape(m.shape)
        if "ray_labels" in sample:  # no ray observed what rotates in from outside the grid
            m = sample["ray_labels"]
            res = np.full((nx * ny, *m.shape[2:]), RAY_UNKNOWN, m.dtype)
            res[ok] = m[sij[ok, 0], sij[ok, 1]]
            out["ray_labels"] = res.reshape(m.shape)
    return out


def radar_origins(manifest: dict) -> np.ndarray:
    """``[N, 3]`` float64 radar position in the grid frame of each of the cache's N frames (in
    shard order): the translation of its bag's ``extrinsic.T_grid_radar``, else (a cache whose
    bag report lacks it) NaN, which :func:`augment_sample` replaces by the frame's LiDAR origin."""
    pose = {b.get("stem"): b.get("extrinsic", {}).get("T_grid_radar") for b in manifest.get("bags", [])}
    rows = []
    for entry in manifest["shards"]:
        t = pose.get(entry.get("bag"))
        xyz = np.asarray(t, np.float64)[:3, 3] if t is not None else np.full(3, np.nan)
        rows.append(np.broadcast_to(xyz, (entry["frames"], 3)))
    return np.concatenate(rows) if rows else np.zeros((0, 3))


def perturb_elevation(points: np.ndarray, origin: np.ndarray, noise_rad: np.ndarray) -> np.ndarray:
    """Rotate each point's elevation, seen from ``origin``, by ``noise_rad``, keeping its range and azimuth.

    Args:
        points: ``[P, >=3]`` x y z ... (grid frame, m); columns past 3 are copied.
        origin: ``[3]`` the sensor position, grid frame (m).
        noise_rad: ``[P]`` elevation change (radians; elevation is measured from the grid's xy plane).
    Returns: the moved points, same shape and dtype.
    """
    v = points[:, :3].astype(np.float64) - origin
    r = np.linalg.norm(v, axis=1)
    az = np.arctan2(v[:, 1], v[:, 0])
    el = np.arcsin(np.clip(v[:, 2] / np.maximum(r, 1e-12), -1.0, 1.0)) + noise_rad
    out = points.copy()
    out[:, :3] = origin + r[:, None] * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    return out


def _randomise_radar(sample: dict, cfg: AugmentConfig, grid: GridSpec, rng: np.random.Generator) -> dict:
    """Density / power / elevation randomisation of the radar points (draws nothing when all are off)."""
    radar = sample["radar"]
    if cfg.keep_min < 1.0:
        k = math.exp(rng.uniform(math.log(cfg.keep_min), 0.0))  # log-uniform kept fraction
        radar = radar[rng.random(radar.shape[0]) < k]
    if cfg.power_offset_db > 0:
        radar = radar.copy()
        radar[:, 3] += np.float32(rng.uniform(-cfg.power_offset_db, cfg.power_offset_db))
    if cfg.elevation_noise_deg > 0:
        origin = np.asarray(sample.get("radar_origin", np.full(3, np.nan)), np.float64)
        if not np.isfinite(origin).all():
            origin = np.asarray(sample["lidar_origin"], np.float64)  # a cache without the radar mount
        sigma = math.radians(rng.uniform(0.0, cfg.elevation_noise_deg))
        radar = perturb_elevation(radar, origin, rng.normal(0.0, sigma, radar.shape[0]))
        radar = radar[grid.in_bounds(radar)]
    return dict(sample, radar=radar)


def augment_sample(sample: dict, cfg: AugmentConfig, grid: GridSpec, rng: np.random.Generator) -> dict:
    """Apply radar density / power / elevation randomisation, then mirror / yaw / radar dropout,
    to one sample and recompute its radar mask."""
    if cfg.keep_min < 1.0 or cfg.power_offset_db > 0 or cfg.elevation_noise_deg > 0:
        sample = _randomise_radar(sample, cfg, grid, rng)
    if cfg.mirror_y_prob > 0 and rng.random() < cfg.mirror_y_prob:
        sample = mirror_y(sample)
    if cfg.yaw_max_deg > 0:
        sample = rotate_yaw(sample, math.radians(rng.uniform(-cfg.yaw_max_deg, cfg.yaw_max_deg)), grid, rng)
    if cfg.radar_dropout > 0 and sample["radar"].shape[0]:
        sample = dict(sample, radar=sample["radar"][rng.random(sample["radar"].shape[0]) >= cfg.radar_dropout])
    sample["radar_mask"] = radar_mask(sample["radar"], grid)
    return sample


class RollsDataset(torch.utils.data.Dataset):
    """Frames of a label cache (``rolls labels``), one paired radar/LiDAR scan per item.

    Args:
        cache: the cache directory.
        indices: global frame indices to expose (a split, or a DDP rank's share); all when None.
        augment: augmentation config, or None for none (validation).
        seed: base seed of the augmentation draws.
        resample_queries: draw each item's occupancy queries afresh from its cached LiDAR
            points (:func:`rolls_core.labels.occupancy_queries`, the cache's ``queries`` config:
            same counts and offsets), so no epoch reuses a fixed set; False serves the cached ones.
        temporal: several scans per item (:mod:`.temporal`); with ``k_max > 1`` the radar is
            ``[P, 6]`` (the age in s last, 0 for the item's own scan), before augmentation.
        temporal_eval: validation: every item takes ``val_k`` scans (default ``k_max``), with
            odometry where the cache has it, drawn the same way every epoch.

    Shards are memory-mapped lazily in each worker process, so the dataset pickles cheaply.
    """

    def __init__(self, cache: str | Path, indices: Sequence[int] | None = None,
                 augment: AugmentConfig | None = None, seed: int = 0, resample_queries: bool = False,
                 temporal: TemporalConfig | None = None, temporal_eval: bool = False):
        self.cache = Path(cache)
        self.manifest = load_manifest(self.cache)
        self.grid = GridSpec.from_dict(self.manifest["grid"])
        shard_of, local = [], []
        for s, entry in enumerate(self.manifest["shards"]):
            shard_of.append(np.full(entry["frames"], s, np.int64))
            local.append(np.arange(entry["frames"], dtype=np.int64))
        self._shard_of = np.concatenate(shard_of) if shard_of else np.zeros(0, np.int64)
        self._local = np.concatenate(local) if local else np.zeros(0, np.int64)
        n = self._shard_of.size
        self.indices = np.arange(n) if indices is None else np.asarray(indices, dtype=np.int64)
        if self.indices.size and (self.indices.min() < 0 or self.indices.max() >= n):
            raise RollsError(f"{self.cache}: frame indices out of range 0..{n - 1}")
        if augment is not None:
            augment.validate()
            if augment.mirror_y_prob > 0 and not math.isclose(self.grid.y_range[0], -self.grid.y_range[1]):
                raise RollsError(f"augment.mirror_y_prob > 0 needs a grid symmetric in y, got y_range "
                                 f"{list(self.grid.y_range)}; set mirror_y_prob: 0")
        self.augment = augment
        self.resample_queries = resample_queries
        self._query_cfg = from_dict(QueryConfig, self.manifest.get("config", {}).get("queries", {}), "queries")
        self._radar_origin = radar_origins(self.manifest)  # [N, 3], per global frame
        self.temporal = temporal if temporal is not None and temporal.enabled else None
        self.temporal_eval = temporal_eval
        if self.temporal is not None:
            temporal.validate()
            check_cache(self.manifest, str(self.cache))
            bags = [entry.get("bag") for entry in self.manifest["shards"]]
            self._bag_of = np.asarray([bags.index(bags[s]) for s in self._shard_of], np.int64)  # first shard of the bag
            mounts = {b.get("stem"): b.get("extrinsic", {}).get("T_grid_radar") for b in self.manifest.get("bags", [])}
            self._mount = [None if mounts.get(b) is None else np.asarray(mounts[b], np.float64) for b in bags]
        self.seed = seed
        self._readers: dict[int, ShardReader] = {}
        self._draws = 0

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_readers"] = {}  # memmaps are reopened in each worker
        return state

    def __len__(self) -> int:
        return int(self.indices.size)

    def frame(self, i: int) -> dict:
        """Frame ``indices[i]`` as numpy arrays, unaugmented (cache field names, plus ``radar_origin``
        ``[3]``: the radar position in the grid frame, NaN where the cache does not record it)."""
        g = int(self.indices[i])
        return dict(self._reader(int(self._shard_of[g])).frame(int(self._local[g])),
                    radar_origin=self._radar_origin[g].copy())

    def _reader(self, s: int) -> ShardReader:
        if s not in self._readers:
            self._readers[s] = ShardReader(self.cache / "shards" / self.manifest["shards"][s]["name"])
        return self._readers[s]

    def _scan(self, g: int) -> dict:
        """Radar ``[P, 5]``, radar stamp and odometry of global frame ``g`` (no other field read)."""
        a = self._reader(int(self._shard_of[g])).arrays
        j = int(self._local[g])
        off = a["radar_offsets"]
        nan = np.full((4, 4), np.nan)
        return {"radar": np.array(a["radar"][off[j]:off[j + 1]], np.float32), "stamp": int(a["stamps"][j, 0]),
                "odom_pose": np.array(a["odom_pose"][j]) if "odom_pose" in a else nan,
                "odom_twist": np.array(a["odom_twist"][j]) if "odom_twist" in a else np.full(6, np.nan)}

    def _temporal_radar(self, i: int) -> np.ndarray:
        """``[P, 6]`` radar of item ``i`` with up to K-1 predecessors of its bag (grid frame, in the grid)."""
        cfg, g = self.temporal, int(self.indices[i])
        if self.temporal_eval:
            rng = np.random.default_rng([self.seed, g, 2])
            k, use_odom = cfg.val_k or cfg.k_max, True
        else:
            rng = np.random.default_rng([self.seed, torch.initial_seed() % (2 ** 32), int(i), self._draws, 2])
            k, use_odom = int(rng.integers(1, cfg.k_max + 1)), bool(rng.random() >= cfg.odom_dropout)
        scans = [self._scan(g)]
        for h in range(g - 1, max(g - k, -1), -1):  # consecutive frames of the same bag, newest first
            if self._bag_of[h] != self._bag_of[g]:
                break
            prev = self._scan(h)
            if not 0 < scans[0]["stamp"] - prev["stamp"] <= cfg.max_age_s * 1e9:
                break
            scans.insert(0, prev)
        radar = stack_scans(scans, self._mount[int(self._shard_of[g])], cfg, use_odom, rng)
        return radar[self.grid.in_bounds(radar)]

    def __getitem__(self, i: int) -> dict:
        sample = self.frame(i)
        if self.augment is not None or self.resample_queries or self.temporal is not None:
            self._draws += 1
        if self.temporal is not None:
            sample["radar"] = self._temporal_radar(i)
            sample["radar_mask"] = radar_mask(sample["radar"], self.grid)
        if self.augment is not None or self.resample_queries:
            rng = np.random.default_rng([self.seed, torch.initial_seed() % (2 ** 32), int(i), self._draws])
        if self.resample_queries:  # before the augmentation, which moves them with the points
            q, lab = occupancy_queries(sample["lidar"], sample["lidar_origin"], rng, self._query_cfg, self.grid)
            sample = dict(sample, queries=q, query_labels=lab.astype(np.uint8))
        if self.augment is not None:
            sample = augment_sample(sample, self.augment, self.grid, rng)
        out = {
            "radar_points": torch.from_numpy(np.ascontiguousarray(sample["radar"], dtype=np.float32)),
            "lidar_points": torch.from_numpy(np.ascontiguousarray(sample["lidar"], dtype=np.float32)),
            "queries": torch.from_numpy(np.ascontiguousarray(sample["queries"], dtype=np.float32)),
            "query_labels": torch.from_numpy(np.asarray(sample["query_labels"], dtype=np.float32)),
            "height_map": torch.from_numpy(np.ascontiguousarray(sample["height_map"], dtype=np.float32)),
            "height_valid": torch.from_numpy(np.ascontiguousarray(sample["height_valid"], dtype=bool)),
            "radar_mask": torch.from_numpy(np.ascontiguousarray(sample["radar_mask"], dtype=bool)),
            "lidar_origin": torch.from_numpy(np.asarray(sample["lidar_origin"], dtype=np.float32)),
            "frame_id": sample["frame_id"],
        }
        for key in ("occ_gt", "bev_labels", "ray_labels"):
            if key in sample:
                out[key] = torch.from_numpy(np.ascontiguousarray(sample[key], dtype=np.uint8))
        return out


def collate(samples: list[dict]) -> dict:
    """Samples -> the training batch dict of ``docs/contracts.md``.

    Variable-length point sets are concatenated with a ``*_batch_idx`` of their frame;
    fixed-size fields are stacked along a new batch dimension B.
    """
    if not samples:
        raise RollsError("collate: empty batch")
    batch = {}
    for key in ("radar_points", "lidar_points"):
        batch[key] = torch.cat([s[key] for s in samples])
        batch[key.replace("_points", "_batch_idx")] = torch.cat(
            [torch.full((s[key].shape[0],), b, dtype=torch.int64) for b, s in enumerate(samples)])
    for key in ("queries", "query_labels", "height_map", "height_valid", "radar_mask", "lidar_origin"):
        batch[key] = torch.stack([s[key] for s in samples])
    for key in ("occ_gt", "bev_labels", "ray_labels"):
        if all(key in s for s in samples):
            batch[key] = torch.stack([s[key] for s in samples])
    batch["frame_ids"] = [s["frame_id"] for s in samples]
    return batch


def split_frames(cache: str | Path, val_fraction: float = 0.1, by: str = "bag",
                 seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Train / validation global frame indices.

    ``by="bag"``: whole bags go to validation (no temporal leakage between neighbouring
    scans); with a single bag, its last ``val_fraction`` of frames is used instead.
    ``by="frame"``: a seeded random split of frames.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise RollsError(f"split: val_fraction must be in [0, 1), got {val_fraction}")
    manifest = load_manifest(cache)
    bag_names = [s["bag"] for s in manifest["shards"]]
    bag_of = np.concatenate([np.full(s["frames"], sorted(set(bag_names)).index(s["bag"]), np.int64)
                             for s in manifest["shards"]]) if bag_names else np.zeros(0, np.int64)
    n = bag_of.size
    rng = np.random.default_rng(seed)
    if by not in ("bag", "frame"):
        raise RollsError(f"split: by must be 'bag' or 'frame', got {by!r}")
    if by == "frame" or len(set(bag_names)) < 2:
        if by == "frame":
            perm = rng.permutation(n)
        else:
            perm = np.arange(n)  # one bag: a contiguous tail, not interleaved neighbours
        n_val = int(round(n * val_fraction))
        val = np.sort(perm[n - n_val:]) if n_val else np.zeros(0, np.int64)
        train = np.sort(perm[:n - n_val])
        return train, val
    bags = rng.permutation(np.unique(bag_of))
    n_val_bags = max(1, int(round(len(bags) * val_fraction))) if val_fraction > 0 else 0
    is_val = np.isin(bag_of, bags[:n_val_bags])
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def rank_indices(indices: Sequence[int], rank: int, world_size: int) -> np.ndarray:
    """This DDP rank's share of ``indices`` (strided, equal lengths by dropping the tail)."""
    idx = np.asarray(indices, dtype=np.int64)
    if not 0 <= rank < world_size:
        raise RollsError(f"rank {rank} outside world size {world_size}")
    n = (idx.size // world_size) * world_size
    return idx[:n][rank::world_size]
