"""``rolls labels`` core: paired scans -> labelled frames -> sharded cache with a manifest.

Build: :func:`build_cache` reads each bag (:mod:`.bags`), labels every paired frame with
:func:`rolls_core.labels.frame.label_frame` and writes shards of at most ``cache.shard_frames`` frames per bag into a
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
from pathlib import Path
from typing import Callable, Iterable

from ..atomic import replace_dir
from ..config import config_hash, to_dict
from ..errors import RollsError
from ..labels.frame import frame_rng, label_frame
from ..labels.semantic import load_label_table
from .bags import iter_paired_scans
from .config import LabelsConfig
from .shards import write_shard

# 2: frames carry ray_labels; 3: frames carry odom_pose / odom_twist (multi-scan training).
# An older cache is rebuilt by the next `rolls labels`; single-scan training still reads it.
CACHE_VERSION = 3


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


def unique_stems(bags: list[Path]) -> list[str]:
    stems, seen = [], {}
    for b in bags:
        name = Path(b).name
        s = (name.rsplit(".", 1)[0] if Path(name).suffix in (".bag", ".mcap", ".db3") else name) or "bag"
        seen[s] = seen.get(s, 0) + 1
        stems.append(s if seen[s] == 1 else f"{s}_{seen[s] - 1}")
    return stems


def read_bag_frames(bag: str | Path, stem: str, cfg: LabelsConfig):
    """:class:`BagFrames` of one bag: its paired scans labelled by :func:`rolls_core.labels.frame.label_frame`.

    The report gains ``gt_source``: ``gt_topic``, ``lidar_labels``, both joined by ``+`` when
    frames differ (a GT message missing for some scans), or ``none``; and the per-source frame
    counts ``gt_source_frames``. Labels see the LiDAR from ``PairedScan.lidar_origin`` (grid frame).
    Each frame also keeps the scan's odometry (``odom_pose``, ``odom_twist``: NaN without it)."""
    report: dict = {"skipped_no_lidar_in_grid": 0, "gt_source": "none", "gt_source_frames": {}}
    counts = report["gt_source_frames"]

    def frames():
        for scan in iter_paired_scans(bag, cfg, report):
            if not cfg.grid.in_bounds(scan.lidar).any():  # e.g. a blinded LiDAR: no label, skip the frame
                report["skipped_no_lidar_in_grid"] += 1
                continue
            frame = label_frame(scan.radar, scan.lidar, scan.lidar_origin, cfg, frame_rng(cfg.cache.seed, stem, scan.index),
                                f"{stem}:{scan.index}", (scan.radar_ns, scan.lidar_ns), scan.gt, scan.lidar_labels,
                                gt_rng=frame_rng(cfg.cache.seed, stem, scan.index, stream=1))
            frame["odom_pose"], frame["odom_twist"] = scan.odom_pose, scan.odom_twist
            source = frame.pop("gt_source", "none")
            counts[source] = counts.get(source, 0) + 1
            report["gt_source"] = "+".join(sorted(k for k in counts if k != "none")) or "none"
            yield frame

    return BagFrames(frames(), report)


def build_cache(bags: list[str | Path], out: str | Path, cfg: LabelsConfig | None = None,
                progress: bool = True, log: Callable[[str], None] | None = None,
                reader: Callable[..., BagFrames] | None = None) -> dict:
    """Label ``bags`` into the cache directory ``out``; returns the manifest.

    ``reader(bag, stem, cfg)`` -> :class:`BagFrames` (default :func:`read_bag_frames`).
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
    reader = reader or read_bag_frames
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "shards").mkdir(parents=True)
    t0 = time.perf_counter()
    bag_reports, shards = [], []
    try:
        bar = tqdm(total=None, unit="frame", desc="rolls labels", disable=not progress, file=sys.stderr)
        for bag, stem in zip(bags, unique_stems(bags)):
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
        replace_dir(tmp, out)  # the old cache disappears only once the new one is complete
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    manifest["reused"] = False
    return manifest
