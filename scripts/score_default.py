"""Score a stage-1 checkpoint on held-out cached frames and bundle it as the default model.

For every frame of ``--val-cache`` the Predictor's occupancy (fast mode, threshold 0.5) and the
raw radar points rasterized into the grid (``raw_radar``, the geometric-costmap reference) are
compared with the simulator's true occupied voxels (``occ_gt``), counting only voxels in the
radar's field of view (``OccupancyResult.visible``, the same mask for both methods). Writes a
weights-only checkpoint (no optimizer state) with these figures in its ``metrics`` and the model
card next to it (``default.md``).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--val-cache", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--timing", default="{}", help="JSON of build timings for the model card")
    args = ap.parse_args()

    from tqdm import tqdm

    from rolls_core import checkpoint
    from rolls_core.atomic import atomic_file
    from rolls_core.data.dataset import RollsDataset
    from rolls_core.eval.baselines import raw_radar_occupancy
    from rolls_core.inference import Predictor

    ckpt = checkpoint.load(args.checkpoint)
    predictor = Predictor.from_checkpoint(args.checkpoint)
    grid = predictor.grid
    data = RollsDataset(args.val_cache)
    inter = {"rolls_stage1": 0, "raw_radar": 0}
    union = dict(inter)
    per_frame = {k: [] for k in inter}
    for i in tqdm(range(len(data)), desc="scoring", unit="frame"):
        f = data.frame(i)
        if "occ_gt" not in f:
            raise SystemExit(f"{args.val_cache}: frame {i} has no occ_gt (not a simulated bag?)")
        res = predictor.predict(np.asarray(f["radar"], np.float32))
        mask = np.broadcast_to(res.visible[:, :, None], grid.shape)
        gt = (np.asarray(f["occ_gt"]) > 0) & mask
        preds = {"rolls_stage1": res.occupancy >= 0.5,
                 "raw_radar": raw_radar_occupancy(np.asarray(f["radar"]), grid) >= 0.5}
        for name, p in preds.items():
            p = p & mask
            a, b = int(np.count_nonzero(p & gt)), int(np.count_nonzero(p | gt))
            inter[name] += a
            union[name] += b
            per_frame[name].append(a / b if b else np.nan)
    val = {f"val_voxel_iou_{k}": inter[k] / max(union[k], 1) for k in inter}
    val.update({f"val_voxel_iou_frame_mean_{k}": float(np.nanmean(v)) for k, v in per_frame.items()})
    val["val_frames"] = len(data)
    metrics = dict(ckpt.metrics)
    metrics.update(val)
    training = dict(ckpt.training)
    training.update(json.loads(args.timing))
    training["source_checkpoint"] = str(args.checkpoint.name)
    model = ckpt.build_model()
    checkpoint.save(args.out, model, stage=ckpt.stage, training=training, metrics=metrics,
                    inference=dict(ckpt.inference), model_id=f"rolls-default-{ckpt.model_id.split('-')[-1]}")
    card = checkpoint.model_card_markdown(checkpoint.load(args.out))
    with atomic_file(args.out.with_suffix(".md"), "w") as f:
        f.write(card)
    print(json.dumps(val, indent=1))
    if val["val_voxel_iou_rolls_stage1"] <= val["val_voxel_iou_raw_radar"]:
        print("WARNING: the model does not beat raw_radar on held-out voxel IoU", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
