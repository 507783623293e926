"""Score a trained checkpoint (stage 1, or its BEV-head run) on held-out cached frames and bundle
it as the default model.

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
from typing import Iterable

import numpy as np


def voxel_iou_figures(frames: Iterable[tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]]) -> dict[str, float]:
    """Voxel IoU of each method over ``frames``, each ``(occ_gt, mask, {method: occupancy})``:
    ``occ_gt`` ``[X, Y, Z]`` class ids (0 free), ``mask`` ``[X, Y, Z]`` bool (the voxels that count),
    ``occupancy`` ``[X, Y, Z]`` probabilities, occupied at >= 0.5.

    Returns ``val_voxel_iou_<method>`` pooled over frames (summed intersections over summed
    unions; NaN when every frame is empty in both) and ``val_voxel_iou_frame_mean_<method>`` the
    mean of the per-frame IoUs (frames empty in both left out).
    """
    from rolls_core.eval.downstream import iou_from_confusion
    from rolls_core.eval.metrics import confusion_matrix, occupancy_iou

    pooled: dict[str, np.ndarray] = {}
    per_frame: dict[str, list[float]] = {}
    for gt, mask, preds in frames:
        for name, occ in preds.items():
            per_frame.setdefault(name, []).append(occupancy_iou(occ, gt, 0.5, mask=mask))
            cm = confusion_matrix(np.asarray(occ) >= 0.5, np.asarray(gt) > 0, 2, mask=mask)
            pooled[name] = pooled.get(name, 0) + cm
    val = {f"val_voxel_iou_{k}": float(iou_from_confusion(cm)[1]) for k, cm in pooled.items()}
    val.update({f"val_voxel_iou_frame_mean_{k}": float(np.nanmean(v)) for k, v in per_frame.items()})
    return val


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

    def frames():
        for i in tqdm(range(len(data)), desc="scoring", unit="frame"):
            f = data.frame(i)
            if "occ_gt" not in f:
                raise SystemExit(f"{args.val_cache}: frame {i} has no occ_gt (not a simulated bag?)")
            radar = np.asarray(f["radar"], np.float32)
            res = predictor.predict(radar)
            yield (f["occ_gt"], np.broadcast_to(res.visible[:, :, None], grid.shape),
                   {"rolls_stage1": res.occupancy, "raw_radar": raw_radar_occupancy(np.asarray(f["radar"]), grid)})

    val = voxel_iou_figures(frames())
    val["val_frames"] = len(data)
    metrics = dict(ckpt.metrics)
    metrics.update(val)
    training = dict(ckpt.training)
    training.update(json.loads(args.timing))
    training["source_checkpoint"] = str(args.checkpoint.name)
    model = ckpt.build_model()
    checkpoint.save(args.out, model, stage=ckpt.stage, training=training, metrics=metrics,
                    inference=dict(ckpt.inference), model_id=f"rolls-default-{ckpt.model_id.split('-')[-1]}")
    if ckpt.calibration:  # the fitted temperature and bias travel with the weights
        checkpoint.with_calibration(args.out, ckpt.calibration, args.out)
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
