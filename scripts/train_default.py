"""Train the bundled default model: ``make train-default``.

1. simulate the training bags (urban / loop / rural, clear and fog) and held-out validation
   bags (other seeds), skipping bags that already exist; the radar's mounting height varies from
   bag to bag (0.4 to 1.5 m, :data:`RADAR_HEIGHTS`) so that one model in the ground-aligned grid
   serves any mounting;
2. ``rolls labels`` them into caches (training, validation, the BEV head's extra bags);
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
sys.path.insert(0, str(ROOT))
# one sequence per preset and weather (6 bags, 618 paired radar scans at 80 LiDAR frames each)
TRAIN_BAGS = [(s, w, 100 + i) for i, (s, w) in enumerate(
    [(s, w) for s in ("urban", "loop", "rural") for w in ("clear", "fog")])]
# the BEV head's extra bags: the same presets and weathers, seeds 106-111
HEAD_BAGS = [(s, w, 106 + i) for i, (s, w) in enumerate([(s, w) for s in ("urban", "loop", "rural")
                                                         for w in ("clear", "fog")])]
VAL_BAGS = [("urban", "clear", 200), ("loop", "clear", 201), ("rural", "clear", 202), ("urban", "fog", 203)]
# radar mounting height (m above the ground) of each training bag, spread over 0.4-1.5 m; the
# held-out bags keep the simulator's rig (0.7 m)
RADAR_HEIGHTS = (0.4, 1.5, 0.7, 1.2, 0.55, 1.0)
# The paper's schedule (AdamW, lr 4e-4, batch 16, 7 epochs: 266 steps here). Longer schedules
# were tried and not kept: batch 8 x 12 epochs (924 steps) on the same bags, and on twice the bags
# (1,848 steps), reached the same held-out voxel IoU (0.178, 0.171 vs 0.176) while the validation
# query loss stopped falling after ~4 epochs, and they did worse on the node's obstacle-grid hit
# rate (test_node.py; README "Default model").
DEFAULT_OVERRIDES = ["threads=2", "num_workers=1"]


def sh(*cmd: str) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def log(msg: str) -> None:
    print(f"train-default: {msg}", file=sys.stderr, flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "default")
    ap.add_argument("--frames", type=int, default=80, help="LiDAR frames per training bag")
    ap.add_argument("--val-frames", type=int, default=20, help="LiDAR frames per validation bag")
    ap.add_argument("--config", type=Path, default=ROOT / "params" / "train_stage1.yaml")
    ap.add_argument("--weights", type=Path, default=ROOT / "rolls_core" / "weights" / "default.pt")
    ap.add_argument("overrides", nargs="*", help="rolls train overrides, e.g. epochs=1")
    args = ap.parse_args()
    from rolls_core.experiments import ensure_bag, ensure_cache, train_or_resume

    work: Path = args.work
    t0 = time.time()

    def bags(spec, frames, heights=None):
        mounts = [None] * len(spec) if heights is None else [
            {"radar_extrinsic": {"xyz": [3.6, 0.15, h], "rpy_deg": [-0.3, -1.5, 0.8]}} for h in heights]
        return [ensure_bag(s, work / "bags", frames, sim=m, hashed=m is not None, workers=2, log=log)
                for s, m in zip(spec, mounts)]

    train_bags, val_bags = bags(TRAIN_BAGS, args.frames, RADAR_HEIGHTS), bags(VAL_BAGS, args.val_frames)
    head_bags = bags(HEAD_BAGS, args.frames, RADAR_HEIGHTS)
    cache = {name: ensure_cache(group, work / "cache" / name, strict=True)
             for name, group in (("train", train_bags), ("val", val_bags), ("train2", head_bags))}
    t_data = time.time() - t0
    # no step budget: each run trains to its config's end (epochs), resumed where it stopped
    run = train_or_resume(args.config, work / "stage1", [f"data.cache=[{cache['train']}]",
                                                        f"data.val_cache=[{cache['val']}]",
                                                        *DEFAULT_OVERRIDES, *args.overrides], log=log)
    # the BEV segmentation head on the frozen stage-1 network (its occupancy stays bit-identical);
    # v2: feature_norm head on 12 bags (v1: no norm, 6 bags)
    seg = train_or_resume(ROOT / "params" / "train_bev_seg.yaml", work / "bev_seg_v2",
                          [f"init_from={run / 'last.pt'}", f"data.cache=[{cache['train']},{cache['train2']}]",
                           f"data.val_cache=[{cache['val']}]", "threads=2", "num_workers=1"], log=log)
    t_train = time.time() - t0 - t_data
    sh(sys.executable, str(ROOT / "scripts" / "score_default.py"), "--checkpoint", str(seg / "last.pt"),
       "--val-cache", str(cache["val"]), "--out", str(args.weights),
       "--timing", json.dumps({"data_s": round(t_data), "train_s": round(t_train)}))
    print(f"default model written to {args.weights} in {(time.time() - t0) / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
