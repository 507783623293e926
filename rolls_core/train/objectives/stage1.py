"""The paper's stage 1 objective, and the one function that computes its loss terms."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ...model import RollsNet, stage1_losses, weighted_loss
from .base import Objective, model_inputs


def stage1_weights(loss_cfg) -> dict[str, float]:
    """The run's ``loss`` weights keyed by the terms they multiply: ``w1 L_h1 + w2 L_h2 + w3 L_occ``."""
    return {"height1": loss_cfg.w1, "height2": loss_cfg.w2, "occ": loss_cfg.w3}


def stage1_terms(out: dict, batch: dict, mask: torch.Tensor, dist) -> dict[str, torch.Tensor]:
    """Unweighted ``{"height1", "height2", "occ"}`` of one batch; the height terms average over
    ``mask [B, X, Y]`` and are rescaled to this process's share of the global mean (``dist.share``),
    so DDP's gradient average equals the global batch's."""
    t = stage1_losses(out, batch, mask)
    share = dist.share(mask.sum())
    return {"height1": t["height1"] * share, "height2": t["height2"] * share, "occ": t["occ"]}


class Stage1(Objective):
    """The paper's stage 1: L = w1 L_height^1 + w2 L_height^2 + w3 L_occ on LiDAR pseudo labels.

    Validation figures (held-out frames): ``loss`` and its terms (global means), ``query_acc``
    (occupancy queries classified right at p = 0.5), ``occ_iou`` (IoU of occupied queries:
    TP / (TP + FP + FN)), ``height_mae`` / ``height1_mae`` (mean |height - LiDAR height| in m of
    head 2 / head 1 over the masked cells ``radar_mask & height_valid``).

    A subclass changes what is trained by overriding :meth:`terms` (more terms) and
    :meth:`loss_weights` (their weights); :meth:`loss` applies the weights, in one place.
    """

    def build_model(self) -> nn.Module:
        return RollsNet(self.cfg.model, self.grid)

    def height_mask(self, batch: dict) -> torch.Tensor:
        """``[B, X, Y]`` bool: the cells the height losses average over (paper's M)."""
        return batch["radar_mask"] & batch["height_valid"]

    def forward(self, model: nn.Module, batch: dict) -> dict:
        points, bidx, B = model_inputs(batch, self.cfg.model.input_key)
        return model(points, bidx, B, batch["queries"])

    def loss_weights(self) -> dict[str, float]:
        return stage1_weights(self.cfg.loss)

    def terms(self, out: dict, batch: dict) -> dict[str, torch.Tensor]:
        """Unweighted loss terms of one batch from the :meth:`forward` output."""
        return stage1_terms(out, batch, self.height_mask(batch), self.dist)

    def loss(self, model: nn.Module, batch: dict) -> dict[str, torch.Tensor]:
        t = self.terms(self.forward(model, batch), batch)
        return {"loss": weighted_loss(t, self.loss_weights()), **t}

    @torch.no_grad()
    def val_sums(self, model: nn.Module, batch: dict) -> dict[str, torch.Tensor]:
        out = self.forward(model, batch)
        logits, labels = out["occ_logits"], batch["query_labels"] > 0.5
        pred = logits > 0
        m = self.height_mask(batch)
        target = batch["height_map"]
        e1 = (out["height1"] - target)[m]
        e2 = (out["height2"] - target)[m]
        bce = F.binary_cross_entropy_with_logits(logits, labels.to(logits.dtype), reduction="sum")
        return {"queries": torch.tensor(float(labels.numel())), "cells": m.sum().to(torch.float64),
                "tp": (pred & labels).sum(), "fp": (pred & ~labels).sum(), "fn": (~pred & labels).sum(),
                "correct": (pred == labels).sum(), "bce": bce, "sq1": (e1 * e1).sum(), "sq2": (e2 * e2).sum(),
                "abs1": e1.abs().sum(), "abs2": e2.abs().sum()}

    def val_metrics(self, s: dict[str, float]) -> dict[str, float]:
        cells, q = max(s["cells"], 1.0), max(s["queries"], 1.0)
        t = {"height1": s["sq1"] / cells, "height2": s["sq2"] / cells, "occ": s["bce"] / q}
        return {"loss": weighted_loss(t, stage1_weights(self.cfg.loss)), **t,
                "query_acc": s["correct"] / q, "occ_iou": s["tp"] / max(s["tp"] + s["fp"] + s["fn"], 1.0),
                "height_mae": s["abs2"] / cells, "height1_mae": s["abs1"] / cells}
