"""``rolls simulate``: paired 4D radar / LiDAR scans into a rosbag2 (DESIGN.md section 8)."""
from __future__ import annotations

import argparse
import json

SCENARIOS = ("urban", "loop", "rural", "suburb", "parking", "industrial", "open", "mixed")
RADAR_PRESET_NAMES = ("default", "ti_iwr6843", "conti_ars548", "oculii_eagle", "zf_frgen21")
WEATHERS = ("clear", "fog", "smoke")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", choices=SCENARIOS, default=None, help="world preset (default: urban)")
    parser.add_argument("--weather", choices=WEATHERS, default=None, help="weather (default: clear)")
    parser.add_argument("--radar", dest="radar_preset", choices=RADAR_PRESET_NAMES, default=None,
                        help="simulated radar after a real sensor (SimConfig radar_preset; default: default, the "
                             "simulator's own); decode its bag with data.sensor / --sensor of the same name")
    parser.add_argument("--frames", type=int, default=None, help="number of LiDAR scans at 10 Hz (default: 100)")
    parser.add_argument("--seed", type=int, default=None, help="random seed: same seed, same bag (default: 0)")
    parser.add_argument("--out", required=True, help="output rosbag2 directory")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="rosbag2 storage (default: mcap)")
    parser.add_argument("--preview", default=None, metavar="PNG", help="also draw a BEV preview of the middle frame")
    parser.add_argument("--config", default=None, metavar="YAML", help="SimConfig YAML (sensor models, extrinsics)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a SimConfig value, e.g. --set radar.ghost_rate=0.05 (repeatable)")
    parser.add_argument("--radar-height", type=float, default=None, metavar="M",
                        help="radar mount height above the ground (m; default 0.7): radar_extrinsic.xyz z")
    parser.add_argument("--lidar-height", type=float, default=None, metavar="M",
                        help="LiDAR mount height above the ground (m; default 1.85): lidar_extrinsic.xyz z")
    parser.add_argument("--workers", type=int, default=1, help="processes computing frames (default: 1)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from . import load_sim_config, simulate_bag

    # flags given on the command line win over --config, which wins over the SimConfig defaults
    overrides = [f"{k}={getattr(args, k)}" for k in ("scenario", "weather", "frames", "seed", "radar_preset")
                 if getattr(args, k) is not None] + list(args.overrides)
    from ..errors import RollsError

    if args.workers < 1:
        raise RollsError(f"--workers must be >= 1, got {args.workers}")
    cfg = load_sim_config(args.config, overrides)
    for name, height in (("radar_extrinsic", args.radar_height), ("lidar_extrinsic", args.lidar_height)):
        if height is not None:
            mount = getattr(cfg, name)
            mount.xyz = (mount.xyz[0], mount.xyz[1], height)
    cfg.validate()
    summary = simulate_bag(cfg, args.out, storage=args.storage, progress=not args.quiet, preview=args.preview,
                           workers=args.workers)
    print(json.dumps(summary))
    return 0
