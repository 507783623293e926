"""Train the bundled default model: ``make train-default``.

1. simulate the training bags (urban / loop / rural, clear and fog) and held-out validation
   bags (other seeds), skipping bags that already exist;
2. ``rolls labels`` them into two caches;
3. ``rolls train --config params/train_stage1.yaml`` (stage 1; schedule below), then the BEV
   segmentation head on the frozen network (``params/train_bev_seg.yaml``) on twice the bags
   (the training bags plus six more seeds: semantic ground truth for more scenes; the frozen
   occupancy network is unchanged by it);
4. score the result on the held-out frames against the simulator's true occupancy, beside the
   raw radar points rasterized into the grid (the geometric-costmap reference), and write
   ``rolls_core/weights/default.pt`` (weights only) and its model card ``default.md``.

Everything lands under ``--work`` (default ``runs/default``); re-running reuses finished steps.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# one sequence per preset and weather (6 bags, 618 paired radar scans at 80 LiDAR frames each)
TRAIN_BAGS = [(s, w, 100 + i) for i, (s, w) in enumerate(
    [(s, w) for s in ("urban", "loop", "rural") for w in ("clear", "fog")])]
# the BEV head's extra bags: the same presets and weathers, seeds 106-111
HEAD_BAGS = [(s, w, 106 + i) for i, (s, w) in enumerate([(s, w) for s in ("urban", "loop", "rural")
                                                         for w in ("clear", "fog")])]
VAL_BAGS = [("urban", "clear", 200), ("loop", "clear", 201), ("rural", "clear", 202), ("urban", "fog", 203)]
# The paper's schedule (AdamW, lr 4e-4, batch 16, 7 epochs: 266 steps here). Longer schedules
# were tried and not kept: batch 8 x 12 epochs (924 steps) on the same bags, and on twice the bags
# (1,848 steps), reached the same held-out voxel IoU (0.178, 0.171 vs 0.176) while the validation
# query loss stopped falling after ~4 epochs, and they did worse on the node's obstacle-grid hit
# rate (test_node.py; README "Default model").
DEFAULT_OVERRIDES = ["threads=2", "num_workers=1"]


def sh(*cmd: str) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "default")
    ap.add_argument("--frames", type=int, default=80, help="LiDAR frames per training bag")
    ap.add_argument("--val-frames", type=int, default=20, help="LiDAR frames per validation bag")
    ap.add_argument("--config", type=Path, default=ROOT / "params" / "train_stage1.yaml")
    ap.add_argument("--weights", type=Path, default=ROOT / "rolls_core" / "weights" / "default.pt")
    ap.add_argument("overrides", nargs="*", help="rolls train overrides, e.g. epochs=1")
    args = ap.parse_args()
    bindir = Path(sys.executable).parent
    rolls = str(bindir / "rolls")
    work: Path = args.work
    (work / "bags").mkdir(parents=True, exist_ok=True)
    t0 = time.time()

    def bags(spec, frames):
        out = []
        for scenario, weather, seed in spec:
            bag = work / "bags" / f"{scenario}_{weather}_{seed}"
            if not bag.exists():
                sh(rolls, "simulate", "--scenario", scenario, "--weather", weather, "--frames", str(frames),
                   "--seed", str(seed), "--out", str(bag), "--workers", "2", "--quiet")
            out.append(bag)
        return out

    train_bags, val_bags = bags(TRAIN_BAGS, args.frames), bags(VAL_BAGS, args.val_frames)
    head_bags = bags(HEAD_BAGS, args.frames)
    for name, group in (("train", train_bags), ("val", val_bags), ("train2", head_bags)):
        cmd = [rolls, "labels", "--out", str(work / "cache" / name), "--no-progress", "--strict"]
        for b in group:
            cmd += ["--bag", str(b)]
        sh(*cmd)
    t_data = time.time() - t0
    run = work / "stage1"
    resume = ["--resume"] if (run / "last.pt").exists() else []
    sh(rolls, "train", "--config", str(args.config), "--out", str(run), *resume,
       f"data.cache=[{work / 'cache' / 'train'}]", f"data.val_cache=[{work / 'cache' / 'val'}]",
       *DEFAULT_OVERRIDES, *args.overrides)
    # the BEV segmentation head on the frozen stage-1 network (its occupancy stays bit-identical)
    seg = work / "bev_seg_v2"  # v2: feature_norm head on 12 bags (v1: no norm, 6 bags)
    resume = ["--resume"] if (seg / "last.pt").exists() else []
    sh(rolls, "train", "--config", str(ROOT / "params" / "train_bev_seg.yaml"), "--out", str(seg), *resume,
       f"init_from={run / 'last.pt'}", f"data.cache=[{work / 'cache' / 'train'},{work / 'cache' / 'train2'}]",
       f"data.val_cache=[{work / 'cache' / 'val'}]", "threads=2", "num_workers=1")
    t_train = time.time() - t0 - t_data
    sh(str(bindir / "python"), str(ROOT / "scripts" / "score_default.py"), "--checkpoint", str(seg / "last.pt"),
       "--val-cache", str(work / "cache" / "val"), "--out", str(args.weights),
       "--timing", json.dumps({"data_s": round(t_data), "train_s": round(t_train)}))
    print(f"default model written to {args.weights} in {(time.time() - t0) / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
