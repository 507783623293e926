"""``rolls labels`` core: paired scans -> labelled frames -> sharded cache with a manifest.

Build: :func:`build_cache` reads each bag (:mod:`.bags`), labels every paired frame with
:func:`label_frame` and writes shards of at most ``cache.shard_frames`` frames per bag into a
temporary directory next to ``out``, then renames it into place. A bag that fails (truncated,
corrupt, missing topics or extrinsics) is reported by name and skipped; the others are cached.
Reuse: the manifest's ``key`` hashes the config and each bag's (path, size, mtime); the same
key means the cache is returned as is, any change rebuilds it.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
import time
import zlib
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from ..config import config_hash, to_dict
from ..errors import RollsError
from ..grid import GridSpec
from ..labels import height_map, inside_grid, occupancy_queries, radar_mask
from ..labels.semantic import MAX_CLASS, UNKNOWN, lidar_label_gt_points, load_label_table, observed_free
from .config import LabelsConfig
from .shards import write_shard

CACHE_VERSION = 1
FLOAT16_MAX = float(np.finfo(np.float16).max)
GROUND = 1  # DESIGN.md section 4 class ids: 0 unlabeled, 1 ground, 2.. objects


def occupancy_gt(gt_points: np.ndarray, grid: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    """Simulator ground truth -> ``occ_gt [X, Y, Z]`` and ``bev_labels [X, Y]`` (uint8 class ids).

    ``gt_points [N, 4]``: occupied voxel centres x y z (grid frame) and their class label.
    In ``occ_gt`` 0 means free, so an occupied voxel labelled 0 (unlabeled) is stored as 255;
    labels above 253 are clipped to 253 (254 is reserved for unknown, :func:`lidar_occupancy_gt`).
    BEV rule: the class of the highest occupied non-ground voxel of the column; a column with
    only ground is ground (1); an empty column is 0. (Poles and vehicles beat the road under them.)
    """
    nx, ny, nz = grid.shape
    occ = np.zeros((nx, ny, nz), np.uint8)
    bev = np.zeros((nx, ny), np.uint8)
    p = np.asarray(gt_points, dtype=np.float64)
    if p.size == 0:
        return occ, bev
    inside = inside_grid(p, grid)
    idx = grid.point_to_index(p[inside])
    idx = np.minimum(idx, np.array([nx - 1, ny - 1, nz - 1]))
    lab = p[inside, 3].astype(np.int64)
    lab = np.where(lab <= 0, 255, np.minimum(lab, MAX_CLASS)).astype(np.uint8)
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = lab
    flat = idx[:, 0] * ny + idx[:, 1]
    bev_flat = bev.reshape(-1)
    bev_flat[flat[lab == GROUND]] = GROUND
    top = np.full(nx * ny, -1, np.int64)
    obj = lab != GROUND
    np.maximum.at(top, flat[obj], idx[obj, 2])  # highest non-ground voxel per column
    cols = np.flatnonzero(top >= 0)
    bev_flat[cols] = occ.reshape(nx * ny, nz)[cols, top[cols]]
    return occ, bev


def lidar_occupancy_gt(lidar: np.ndarray, classes: np.ndarray, origin: np.ndarray, grid: GridSpec,
                       rng: np.random.Generator, max_rays: int = 16384, free_margin: float = 0.4
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Labelled LiDAR -> ``occ_gt [X, Y, Z]`` / ``bev_labels [X, Y]`` uint8 that know what they do not know.

    ``lidar [N, >=3]`` points (grid frame, m) with ``classes [N]`` rolls ids, seen from
    ``origin [3]``. Observed occupied: the hit voxels, class by the per-voxel vote
    (:func:`..labels.semantic.lidar_label_gt_points`) and the simulator's rules
    (:func:`occupancy_gt`: 255 for an occupied voxel with only unlabeled points). Observed free
    (0): voxels that up to ``max_rays`` rays passed through before their return
    (:func:`..labels.semantic.observed_free`; rays onto ground stop a voxel height above it).
    Everything else is :data:`UNKNOWN` (254).
    BEV: columns with a hit follow :func:`occupancy_gt`; a column without a hit is unknown
    even when rays crossed it (its ground may just lie between two beams; docs/readme/data.md).
    """
    occ, bev = occupancy_gt(lidar_label_gt_points(lidar, classes, grid), grid)
    free = observed_free(lidar, origin, grid, rng, max_rays, free_margin, ground=np.asarray(classes) == GROUND)
    occ[(occ == 0) & ~free] = UNKNOWN
    hit = (occ != 0) & (occ != UNKNOWN)
    bev[~hit.any(axis=2)] = UNKNOWN
    return occ, bev


def frame_ground_truth(lidar: np.ndarray, origin: np.ndarray, cfg: LabelsConfig, rng: np.random.Generator,
                       gt_points: np.ndarray | None = None, lidar_labels: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray, str] | None:
    """``(occ_gt, bev_labels, source)`` of one frame, or None: the GT topic's voxels when given
    (``source`` ``gt_topic``), else the LiDAR's own labels (``lidar_labels``, via
    :func:`lidar_occupancy_gt` with ``data.label_rays`` / ``data.label_free_margin``).
    The one code path of ``rolls labels`` and ``rolls eval``."""
    if gt_points is not None:
        return (*occupancy_gt(gt_points, cfg.grid), "gt_topic")
    if lidar_labels is not None:
        return (*lidar_occupancy_gt(lidar, lidar_labels, origin, cfg.grid, rng, cfg.data.label_rays,
                                    cfg.data.label_free_margin), "lidar_labels")
    return None


def label_frame(radar: np.ndarray, lidar: np.ndarray, origin: np.ndarray, cfg: LabelsConfig,
                rng: np.random.Generator, frame_id: str, stamps: tuple[int, int] = (0, 0),
                gt_points: np.ndarray | None = None, lidar_labels: np.ndarray | None = None,
                gt_rng: np.random.Generator | None = None) -> dict:
    """One paired scan -> the cache fields of one frame (see :mod:`.shards`).

    Args:
        radar: ``[P, 5]`` radar points already in the grid frame.
        lidar: ``[N, 5]`` LiDAR points (x y z intensity 0), grid frame (= LiDAR frame).
        origin: ``[3]`` LiDAR sensor position, grid frame (zeros when grid frame = LiDAR frame).
        rng: the frame's randomness (query sampling, subsampling).
        gt_points: ``[M, 4]`` simulator ground truth voxel centres + label, or None.
        lidar_labels: ``[N]`` uint8 rolls classes of ``lidar``'s rows, or None; used for the
            ground truth when ``gt_points`` is None (:func:`frame_ground_truth`).
        gt_rng: randomness of the ground truth's ray subset (default ``rng``);
            :func:`frame_rng` ``stream=1`` lets ``rolls eval`` draw the same rays.
    Sets ``frame["gt_source"]`` (not stored in the cache) when there is ground truth.
    """
    grid = cfg.grid
    radar = np.asarray(radar, np.float32)
    lidar = np.asarray(lidar, np.float32)
    lidar_in = lidar[inside_grid(lidar, grid)]
    queries, labels = occupancy_queries(lidar_in, origin, rng, cfg.queries, grid)
    hmap, hvalid = height_map(lidar_in, grid)
    radar_in = radar[inside_grid(radar, grid)]
    keep = cfg.cache.lidar_max_points
    if keep and lidar_in.shape[0] > keep:
        lidar_in = lidar_in[np.sort(rng.choice(lidar_in.shape[0], keep, replace=False))]
    if cfg.cache.lidar_dtype == "float16":
        if lidar_in.size and np.abs(lidar_in[:, 3]).max() > FLOAT16_MAX:  # e.g. uint16 reflectivity
            lidar_in = lidar_in.copy()
            np.clip(lidar_in[:, 3], -FLOAT16_MAX, FLOAT16_MAX, out=lidar_in[:, 3])
        lidar_in = lidar_in.astype(np.float16)
    frame = {
        "frame_id": frame_id, "radar": radar_in, "lidar": lidar_in, "queries": queries,
        "query_labels": labels.astype(np.uint8), "height_map": hmap, "height_valid": hvalid,
        "radar_mask": radar_mask(radar_in, grid), "lidar_origin": np.asarray(origin, np.float32).reshape(3),
        "stamps": np.asarray(stamps, np.int64),
    }
    gt = frame_ground_truth(lidar, origin, cfg, rng if gt_rng is None else gt_rng, gt_points, lidar_labels)
    if gt is not None:
        frame["occ_gt"], frame["bev_labels"], frame["gt_source"] = gt
    return frame


def frame_rng(seed: int, stem: str, index: int, stream: int = 0) -> np.random.Generator:
    """Deterministic per-frame generator: same (seed, bag, radar index) -> same queries.
    ``stream`` > 0 gives independent generators of the same frame (1: the ground truth's rays)."""
    return np.random.default_rng([seed, zlib.crc32(stem.encode()), index] + ([stream] if stream else []))


def bag_fingerprint(path: Path) -> dict:
    """Identity of a bag for cache reuse: resolved path, total size and newest mtime."""
    path = Path(path)
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    stats = [p.stat() for p in files]
    return {"path": str(path.resolve()), "size": int(sum(s.st_size for s in stats)),
            "mtime_ns": int(max((s.st_mtime_ns for s in stats), default=0))}


def cache_key(bags: list[Path], cfg: LabelsConfig) -> str:
    key = {"version": CACHE_VERSION, "config": to_dict(cfg), "bags": [bag_fingerprint(b) for b in bags]}
    table = cfg.data.label_table
    if table and Path(table).is_file():  # an edited table file must rebuild the cache
        key["label_table"] = sorted(load_label_table(table).items())
    return config_hash(key)


class BagFrames:
    """What a bag reader yields for :func:`build_cache`: an iterator of paired frames plus
    the bag's report (counts, topics, extrinsic) filled in as it is consumed."""

    def __init__(self, frames: Iterable[dict], report: dict):
        self.frames = frames
        self.report = report


def _write_bag(bag_frames: BagFrames, stem: str, shard_root: Path, cfg: LabelsConfig, tick: Callable[[], None]
               ) -> list[dict]:
    shards, pending = [], []

    def flush() -> None:
        entry = write_shard(shard_root / f"{stem}_{len(shards):05d}", pending)
        entry["bag"] = stem
        shards.append(entry)
        pending.clear()

    for frame in bag_frames.frames:
        pending.append(frame)
        tick()
        if len(pending) >= cfg.cache.shard_frames:
            flush()
    if pending:
        flush()
    return shards


def _unique_stems(bags: list[Path]) -> list[str]:
    stems, seen = [], {}
    for b in bags:
        name = Path(b).name
        s = (name.rsplit(".", 1)[0] if Path(name).suffix in (".bag", ".mcap", ".db3") else name) or "bag"
        seen[s] = seen.get(s, 0) + 1
        stems.append(s if seen[s] == 1 else f"{s}_{seen[s] - 1}")
    return stems


def build_cache(bags: list[str | Path], out: str | Path, cfg: LabelsConfig | None = None,
                progress: bool = True, log: Callable[[str], None] | None = None,
                reader: Callable[..., BagFrames] | None = None) -> dict:
    """Label ``bags`` into the cache directory ``out``; returns the manifest.

    ``reader(bag, stem, cfg)`` -> :class:`BagFrames` (default :func:`.bags.read_bag_frames`).
    Raises :class:`RollsError` when no bag yields a frame; otherwise failed bags are listed in
    the manifest (``bags[i]["status"] == "failed"``, ``"error"``) and logged by name.
    """
    from tqdm import tqdm

    cfg = cfg or LabelsConfig()
    log = log or (lambda msg: tqdm.write(msg, file=sys.stderr))  # keeps the progress bar on its own line
    bags = [Path(b) for b in bags]
    if not bags:
        raise RollsError("rolls labels: no --bag given")
    for b in bags:
        if not b.exists():
            raise RollsError(f"{b}: no such bag")
    out = Path(out)
    key = cache_key(bags, cfg)
    manifest_path = out / "manifest.json"
    if out.exists() and not manifest_path.exists() and (not out.is_dir() or any(out.iterdir())):
        raise RollsError(f"{out}: exists and is not a label cache; refusing to replace it")
    if manifest_path.exists():
        try:
            old = json.loads(manifest_path.read_text())
        except (OSError, ValueError):
            old = {}
        if old.get("key") == key:
            log(f"rolls labels: cache {out} is up to date ({old.get('frames', 0)} frames), reusing it")
            old["reused"] = True
            return old
        log(f"rolls labels: config or bags changed since {out} was built, rebuilding")
    if reader is None:
        from .bags import read_bag_frames as reader
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "shards").mkdir(parents=True)
    t0 = time.perf_counter()
    bag_reports, shards = [], []
    try:
        bar = tqdm(total=None, unit="frame", desc="rolls labels", disable=not progress, file=sys.stderr)
        for bag, stem in zip(bags, _unique_stems(bags)):
            bar.set_postfix_str(bag.name)
            report = {"path": str(bag), "stem": stem, **bag_fingerprint(bag)}
            try:
                bf = reader(bag, stem, cfg)
                report.update(bf.report)
                bag_shards = _write_bag(bf, stem, tmp / "shards", cfg, lambda: bar.update(1))
                report.update(bf.report)  # counts are final once the frames are consumed
                report.update(status="ok", frames=int(sum(s["frames"] for s in bag_shards)))
                shards.extend(bag_shards)
                unpaired = report.get("unpaired_radar", 0)
                if unpaired:
                    log(f"rolls labels: {bag}: {unpaired} of {report.get('radar_scans')} radar scans had no "
                        f"LiDAR scan within {cfg.data.pair_tolerance * 1e3:g} ms and were skipped")
            except Exception as exc:  # noqa: BLE001 -- a bad bag must not stop the others; reported by name
                for d in (tmp / "shards").glob(f"{stem}_*"):
                    if d.name[len(stem) + 1:].isdigit():
                        shutil.rmtree(d)
                reason = str(exc) if isinstance(exc, RollsError) else f"{type(exc).__name__}: {exc}"
                reason = reason.removeprefix(f"{bag}: ")  # the bag is named once, by the caller's line
                report.update(status="failed", error=reason, frames=0)
                log(f"rolls labels: {bag}: skipped ({reason})")
            bag_reports.append(report)
        bar.close()
        total = int(sum(s["frames"] for s in shards))
        if total == 0:
            failed = "; ".join(f"{r['path']}: {r.get('error', 'no paired frames')}" for r in bag_reports)
            raise RollsError(f"no frame could be labelled ({failed})")
        manifest = {
            "version": CACHE_VERSION, "key": key, "config_hash": config_hash(cfg), "config": to_dict(cfg),
            "grid": cfg.grid.to_dict(), "num_queries": cfg.queries.num_queries, "frames": total,
            "has_gt": bool(shards) and all((tmp / "shards" / s["name"] / "occ_gt.npy").exists() for s in shards),
            "bags": bag_reports, "shards": shards, "build_seconds": round(time.perf_counter() - t0, 3),
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
        if out.exists():  # swap: the old cache disappears only once the new one is complete
            old_dir = out.parent / f".{out.name}.old-{os.getpid()}"
            os.replace(out, old_dir)
            os.replace(tmp, out)
            shutil.rmtree(old_dir, ignore_errors=True)
        else:
            os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    manifest["reused"] = False
    return manifest
