"""Downstream metrics: per-class IoU and mIoU of BEV segmentation and semantic occupancy.

Labels are the ids of :data:`rolls_core.model.downstream.CLASS_NAMES` (0 empty / free, 1 ground,
2 building, 3 vehicle, 4 pedestrian, 5 vegetation, 6 pole); ground truth 255 (occupied but
unlabeled) is not scored, and 254 (unknown: not observed by a real bag's LiDAR,
:func:`rolls_core.labels.frame.lidar_occupancy_gt`) is not scored by anything. Scoring:

* ``iou_<class>``: ``TP / (TP + FP + FN)`` over all scored cells / voxels of all frames
  (pooled, not averaged per frame); NaN when the class is absent from both prediction and truth.
* ``miou``: mean of the finite IoUs of the semantic classes 1..K-1 (without empty / free, as
  SSC benchmarks do); ``vehicle_iou`` is ``iou_vehicle`` again, reported on its own.
* ``occ_pred`` also gets ``geometry_iou``: occupied (any class, 255 included) vs free, over
  the known voxels (254 left out).

One confusion matrix per task carries everything, so training validation
(:mod:`rolls_core.train.objectives_downstream`) and ``rolls eval`` score the same way.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import RollsError
from ..labels.semantic import UNKNOWN
from .metrics import confusion_matrix, mean_iou

IGNORE_INDEX = 255
TARGET_KEYS = {"bev_seg": "bev_labels", "occ_pred": "occ_gt"}
VEHICLE = 3


def class_names(num_classes: int) -> tuple[str, ...]:
    from ..model.downstream import CLASS_NAMES

    return tuple(CLASS_NAMES[:num_classes]) + tuple(f"class{i}" for i in range(len(CLASS_NAMES), num_classes))


def iou_from_confusion(cm) -> np.ndarray:
    """``[K]`` IoU per class of a ``[K, K]`` confusion matrix (rows truth, columns prediction)."""
    cm = np.asarray(cm, dtype=np.float64)
    tp = np.diag(cm)
    union = cm.sum(0) + cm.sum(1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, tp / union, np.nan)


def downstream_metrics(cm, geometry: tuple[float, float, float] | None = None) -> dict[str, float]:
    """Figures of one task from its confusion matrix ``[K, K]`` (module docstring); ``geometry``:
    optional ``(tp, fp, fn)`` of occupied-vs-free voxels."""
    cm = np.asarray(cm, dtype=np.float64)
    K = cm.shape[0]
    iou = iou_from_confusion(cm)
    out = {f"iou_{n}": float(v) for n, v in zip(class_names(K), iou)}
    out["miou"] = mean_iou(iou, range(1, K))
    out["vehicle_iou"] = float(iou[VEHICLE]) if K > VEHICLE else math.nan
    total = cm.sum()
    out["accuracy"] = float(np.trace(cm) / total) if total else math.nan
    if geometry is not None:
        tp, fp, fn = geometry
        out["geometry_iou"] = tp / (tp + fp + fn) if tp + fp + fn else math.nan
    return out


def geometry_counts(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``[3]`` (tp, fp, fn) of occupied voxels: predicted class > 0 vs truth > 0 (255 included),
    counting only voxels whose truth is known (not :data:`UNKNOWN`)."""
    gt = np.asarray(gt)
    known = gt != UNKNOWN
    p, g = (np.asarray(pred) > 0) & known, (gt > 0) & known
    return np.array([(p & g).sum(), (p & ~g).sum(), (~p & g).sum()], dtype=np.int64)


class DownstreamScores:
    """Accumulates, frame by frame, the confusion matrices of every head of ``model`` (a
    :class:`~rolls_core.model.downstream.RollsDownstreamNet`) against the ground truth.

    ``add_batch(batch)`` takes a training batch (docs/contracts.md, with ``bev_labels`` /
    ``occ_gt``); ``add_frame(points, occ_gt, bev_labels)`` one frame of the model's input points
    ``[N, 5]`` (grid frame) with ``occ_gt [X, Y, Z]`` / ``bev_labels [X, Y]`` uint8 (from
    :func:`rolls_core.labels.frame.occupancy_gt`), as ``rolls eval`` reads them from bags.
    ``summary()`` -> ``{task: {"miou", "vehicle_iou", "iou_<class>", "accuracy",
    ["geometry_iou"], "frames", "confusion"}}``.
    """

    def __init__(self, model, device: str = "cpu"):
        heads = getattr(model, "heads", None)
        if not heads:
            raise RollsError("downstream scores: the model has no downstream head (bev_seg / occ_pred)")
        self.model, self.device, self.heads = model.eval(), device, dict(heads.items())
        self.cms = {t: np.zeros((h.cfg.num_classes,) * 2, np.int64) for t, h in self.heads.items()}
        self.geo = np.zeros(3, np.int64)
        self.frames = 0

    def _score(self, out: dict, targets: dict) -> None:
        for t, h in self.heads.items():
            pred = out[f"{t}_logits"].argmax(1).cpu().numpy()
            gt = np.asarray(targets[TARGET_KEYS[t]])
            # ids >= K and unknown: not scored (as in training)
            scored = np.where((gt < h.cfg.num_classes) & (gt != UNKNOWN), gt, IGNORE_INDEX)
            self.cms[t] += confusion_matrix(pred, scored, h.cfg.num_classes, ignore_index=IGNORE_INDEX)
            if t == "occ_pred":
                self.geo += geometry_counts(pred, gt)

    def add_batch(self, batch: dict) -> None:
        import torch

        missing = [TARGET_KEYS[t] for t in self.heads if TARGET_KEYS[t] not in batch]
        if missing:
            raise RollsError(f"downstream scores: batch {batch.get('frame_ids', ['?'])[:1]} has no {missing} "
                             "(ground truth comes from simulated bags or labelled LiDAR)")
        key = self.model.cfg.input_key
        B = int(batch[TARGET_KEYS[next(iter(self.heads))]].shape[0])
        with torch.inference_mode():
            out = self.model(batch[f"{key}_points"].to(self.device), batch[f"{key}_batch_idx"].to(self.device), B)
        self._score(out, {k: batch[k].cpu().numpy() for k in TARGET_KEYS.values() if k in batch})
        self.frames += B

    def add_frame(self, points, occ_gt=None, bev_labels=None) -> None:
        import torch

        pts = torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32))
        batch = {f"{self.model.cfg.input_key}_points": pts,
                 f"{self.model.cfg.input_key}_batch_idx": torch.zeros(len(pts), dtype=torch.int64)}
        for key, gt in (("occ_gt", occ_gt), ("bev_labels", bev_labels)):
            if gt is not None:
                batch[key] = torch.from_numpy(np.asarray(gt, dtype=np.uint8)[None])
        self.add_batch(batch)

    def summary(self) -> dict[str, dict]:
        return {t: {**downstream_metrics(self.cms[t], tuple(map(float, self.geo)) if t == "occ_pred" else None),
                    "frames": self.frames, "confusion": self.cms[t].tolist()} for t in self.heads}


def evaluate_downstream(model, batches, device: str = "cpu") -> dict[str, dict]:
    """Score every head of ``model`` on ``batches`` (training batch dicts); see :class:`DownstreamScores`."""
    scores = DownstreamScores(model, device)
    was_training = model.training
    try:
        for batch in batches:
            scores.add_batch(batch)
    finally:
        model.train(was_training)
    return scores.summary()


def downstream_markdown(results: dict[str, dict]) -> str:
    """``## Downstream tasks`` table of ``{method: {task: summary}}`` (``DownstreamScores.summary``);
    empty string when there is nothing to show."""
    if not results:
        return ""
    names = None
    lines = ["", "## Downstream tasks", "",
             "Per-class IoU pooled over all evaluated frames; mIoU over the semantic classes "
             "(empty / free left out).", ""]
    for method, tasks in results.items():
        for task, s in tasks.items():
            if names is None:
                names = [k[4:] for k in s if k.startswith("iou_")]
                lines += ["| method | task | frames | mIoU | vehicle IoU | " + " | ".join(names) + " |",
                          "|" + "---|" * (5 + len(names))]
            cells = [f"{s.get('iou_' + n, math.nan):.3f}" for n in names]
            lines.append(f"| {method} | {task} | {s['frames']} | {s['miou']:.3f} | {s['vehicle_iou']:.3f} | "
                         + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
