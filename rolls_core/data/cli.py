"""``rolls labels --bag BAG [--bag BAG ...] --out CACHE [--config YAML] [--preset P] [overrides]``

Turns rosbag2 (mcap / sqlite3 directories or files) and ROS 1 ``.bag`` recordings into a
labelled, sharded training cache (see :mod:`rolls_core.data.cache`).
"""
from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bag", action="append", required=True, metavar="BAG",
                        help="a rosbag2 directory / .mcap / .db3, or a ROS 1 .bag (repeat for several)")
    parser.add_argument("--out", required=True, metavar="CACHE", help="cache directory to write")
    parser.add_argument("--config", metavar="YAML", help="labels config (data / grid / queries / cache sections)")
    parser.add_argument("--preset", choices=["simulator", "msc_rad4r", "ntu4dradlm"],
                        help="topic preset (overrides data.preset of the config)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--strict", action="store_true",
                        help="exit 1 when any bag failed (default: skip it, report it, exit 0)")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                        help="config overrides, e.g. data.pair_tolerance=0.03 queries.num_queries=4096")


def run(args: argparse.Namespace) -> int:
    from ..config import apply_overrides, from_dict, load_yaml
    from .bags import format_skipped
    from .cache import build_cache
    from .recovery import format_recovery
    from .config import LabelsConfig

    data = load_yaml(args.config) if args.config else {}
    if args.preset:
        data.setdefault("data", {})["preset"] = args.preset
    apply_overrides(data, list(args.overrides))
    cfg = from_dict(LabelsConfig, data, args.config or "config")
    man = build_cache(args.bag, args.out, cfg, progress=not args.no_progress)
    failed = [b for b in man["bags"] if b.get("status") == "failed"]
    ok = len(man["bags"]) - len(failed)
    verb = "reused" if man.get("reused") else "wrote"
    print(f"rolls labels: {verb} {args.out}: {man['frames']} frames from {ok} bag(s) in {len(man['shards'])} "
          f"shard(s); ground truth: {'yes' if man['has_gt'] else 'no'}")
    for b in man["bags"]:
        if b.get("status") == "ok":
            ext = b.get("extrinsic", {})
            print(f"  {b['path']}: {b['frames']} frames, {b.get('unpaired_radar', 0)} of {b.get('radar_scans', 0)} "
                  f"radar scans unpaired, extrinsic {ext.get('from')}->{ext.get('to')} from {ext.get('source')}")
            grid = b.get("grid_frame", {})
            if grid.get("source") == "ground_fit":
                fit = b["ground_fit"]
                print(f"    grid frame {grid['frame']} from a ground-plane fit of {fit['scans']} LiDAR scan(s): LiDAR "
                      f"{fit['height']:.3f} m above the ground, normal {fit['normal']} (LiDAR frame), "
                      f"{fit['inlier_share']:.0%} inliers")
            elif grid:
                print(f"    grid frame {grid['frame']}: LiDAR pose from {grid['source']}")
            if b.get("recovery"):
                print(f"    recovery: {format_recovery(b['recovery'])}")
            for entry in b.get("skipped_clouds", []):
                print(f"    {format_skipped(entry)}")
        else:
            print(f"  {b['path']}: FAILED: {b.get('error')}")
    return 1 if failed and args.strict else 0
