"""Downstream objectives ``bev_seg`` and ``occ_pred`` (paper section III.D) for the one loop.

The model is :class:`~rolls_core.model.downstream.RollsDownstreamNet`: RollsNet plus one head,
initialised from a stage-1/2 checkpoint with the run's ``init_from`` (backbone weights match
by name; the head starts fresh). ``objective_options``:

* ``freeze_backbone`` (false): train the head only; the backbone, its BatchNorm statistics and
  hence the model's occupancy output stay exactly those of the ``init_from`` checkpoint.
* ``class_weights`` ([]: all 1): K per-class weights of the cross-entropy, ids 0..K-1.
* ``stage1_weight`` (0): adds ``stage1_weight * (w1 L_h1 + w2 L_h2 + w3 L_occ)`` (the run's
  ``loss`` weights) so a fine-tuned backbone keeps its occupancy skill; needs the cache's queries.
* ``backbone_lr_scale`` (1): the backbone's learning rate is the schedule's times this (the head
  keeps the full rate): the usual transfer-learning knob (e.g. the paper's 1e-4 for a pre-trained
  backbone under a fresh head at 1e-3). docs/readme/downstream.md says what it did here.
* ``head``: :class:`~rolls_core.model.downstream.DownstreamConfig` (score MLP, U-Net widths).

Loss: cross-entropy over BEV cells (``bev_labels``) or voxels (``occ_gt``), mean over the
scored targets weighted by their class weight; ground truth 255 (occupied but unlabeled) is
ignored, and so are 254 (unknown: unobserved by a real bag's LiDAR) and class ids >= K.
Id 0 (empty column / free voxel) is a class of its own.
Validation: the figures of :func:`rolls_core.eval.downstream.downstream_metrics` (per-class
IoU, ``miou`` over classes 1..K-1, ``vehicle_iou``, ``accuracy``; ``geometry_iou`` for
``occ_pred``) plus ``loss``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ...errors import RollsError
from ...eval.downstream import IGNORE_INDEX, TARGET_KEYS, UNKNOWN, downstream_metrics
from ...model import weighted_loss
from ...model.downstream import DownstreamConfig, RollsDownstreamNet
from .base import Objective, model_inputs
from .stage1 import stage1_terms, stage1_weights


@dataclass
class DownstreamOptions:
    """``objective_options`` of ``bev_seg`` / ``occ_pred`` (module docstring)."""

    freeze_backbone: bool = False
    class_weights: list[float] = field(default_factory=list)
    stage1_weight: float = 0.0
    backbone_lr_scale: float = 1.0
    head: DownstreamConfig = field(default_factory=DownstreamConfig)

    def validate(self) -> None:
        if self.class_weights and (len(self.class_weights) != self.head.num_classes
                                   or any(not w >= 0 for w in self.class_weights)):
            raise RollsError(f"class_weights: need {self.head.num_classes} values >= 0 (one per class id), "
                             f"got {self.class_weights}")
        if self.stage1_weight < 0:
            raise RollsError(f"stage1_weight must be >= 0, got {self.stage1_weight}")
        if not self.backbone_lr_scale > 0:
            raise RollsError(f"backbone_lr_scale must be > 0 (freeze_backbone: true freezes it), "
                             f"got {self.backbone_lr_scale}")
        if self.freeze_backbone and self.stage1_weight > 0:
            raise RollsError("stage1_weight > 0 needs a trainable backbone (freeze_backbone: false)")


class DownstreamObjective(Objective):
    """Shared by :class:`BevSeg` and :class:`OccPred`; ``task`` picks head and ground truth."""

    Options = DownstreamOptions
    task = ""

    def build_model(self) -> nn.Module:
        model = RollsDownstreamNet(self.cfg.model, self.grid, {self.task: self.options.head})
        model.freeze_backbone(self.options.freeze_backbone)
        return model

    def param_groups(self, model: nn.Module) -> list[dict]:
        named = list(model.named_parameters())
        head = [p for n, p in named if n.startswith("heads.")]
        backbone = [p for n, p in named if not n.startswith("heads.")]
        return [{"params": backbone, "lr_scale": float(self.options.backbone_lr_scale)},
                {"params": head, "lr_scale": 1.0}]

    def target(self, batch: dict) -> torch.Tensor:
        key = TARGET_KEYS[self.task]
        if key not in batch:
            raise RollsError(f"{self.task}: the training cache has no {key!r} ground truth; build it from "
                             "simulated bags (/eval/occupancy_gt) or LiDAR with a per-point label field")
        t = batch[key].long()
        # foreign ids (>= K) and unknown (unobserved) voxels: not scored
        return torch.where((t >= self.options.head.num_classes) | (t == UNKNOWN), IGNORE_INDEX, t)

    def forward(self, model: nn.Module, batch: dict) -> dict:
        points, bidx, B = model_inputs(batch, self.cfg.model.input_key)
        return model(points, bidx, B, batch["queries"] if self.options.stage1_weight > 0 else None)

    def cross_entropy(self, logits: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(sum of weighted CE, sum of weights)`` over the scored targets."""
        w = (torch.tensor(self.options.class_weights, dtype=logits.dtype, device=logits.device)
             if self.options.class_weights else None)
        ce = F.cross_entropy(logits, target, weight=w, ignore_index=IGNORE_INDEX, reduction="sum")
        valid = target != IGNORE_INDEX
        denom = valid.sum().to(logits.dtype) if w is None else w[target[valid]].sum()
        return ce, denom

    def loss(self, model: nn.Module, batch: dict) -> dict[str, torch.Tensor]:
        out = self.forward(model, batch)
        ce, denom = self.cross_entropy(out[f"{self.task}_logits"], self.target(batch))
        # a mean over this process's targets, rescaled to its share of the global mean (DDP)
        terms = {"ce": ce / denom.clamp_min(1e-6) * self.dist.share(denom)}
        terms["loss"] = terms["ce"]
        if self.options.stage1_weight > 0:  # the stage-1 terms keep a fine-tuned backbone's occupancy skill
            t = stage1_terms(out, batch, batch["radar_mask"] & batch["height_valid"], self.dist)
            terms["stage1"] = weighted_loss(t, stage1_weights(self.cfg.loss))
            terms["loss"] = weighted_loss(terms, {"ce": 1.0, "stage1": self.options.stage1_weight})
        return terms

    @torch.no_grad()
    def val_sums(self, model: nn.Module, batch: dict) -> dict[str, torch.Tensor]:
        points, bidx, B = model_inputs(batch, self.cfg.model.input_key)
        logits = model(points, bidx, B)[f"{self.task}_logits"]
        target = self.target(batch)
        ce, denom = self.cross_entropy(logits, target)
        K = self.options.head.num_classes
        pred, valid = logits.argmax(1), target != IGNORE_INDEX
        cm = torch.bincount(target[valid] * K + pred[valid], minlength=K * K)
        sums = {f"cm_{i}": cm[i] for i in range(K * K)}
        sums.update(ce=ce, weight=denom)
        if self.task == "occ_pred":
            gt = batch[TARGET_KEYS[self.task]]
            known = gt != UNKNOWN  # geometry of the observed voxels only (255 counts as occupied)
            p, g = (pred > 0) & known, (gt > 0) & known
            sums.update(geo_tp=(p & g).sum(), geo_fp=(p & ~g).sum(), geo_fn=(~p & g).sum())
        return sums

    def val_metrics(self, s: dict[str, float]) -> dict[str, float]:
        K = self.options.head.num_classes
        cm = np.array([s[f"cm_{i}"] for i in range(K * K)]).reshape(K, K)
        geo = (s["geo_tp"], s["geo_fp"], s["geo_fn"]) if self.task == "occ_pred" else None
        return {"loss": s["ce"] / max(s["weight"], 1e-6), **downstream_metrics(cm, geo)}


class BevSeg(DownstreamObjective):
    """BEV semantic segmentation: per-cell class ``[B, K, X, Y]`` against ``bev_labels``."""

    task = "bev_seg"


class OccPred(DownstreamObjective):
    """Semantic occupancy prediction: per-voxel free-or-class ``[B, K, X, Y, Z]`` against ``occ_gt``."""

    task = "occ_pred"
