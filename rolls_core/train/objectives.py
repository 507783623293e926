"""Objectives: what a stage trains and how it is scored. A stage's config names one.

The loop (:mod:`rolls_core.train.loop`) only calls :meth:`Objective.build_model`,
:meth:`Objective.loss` and :meth:`Objective.val_sums` / :meth:`Objective.val_metrics`. To add a
stage, subclass :class:`Objective` (or :class:`Stage1`), register it in :data:`OBJECTIVES`, and
write its ``params/train_<stage>.yaml``:

* ``teacher``: ``Stage1`` with ``model.input_key: lidar`` and no radar mask on the height terms;
* ``stage2``: loads a frozen teacher from ``objective_options`` in ``__init__`` and adds an
  agreement term with the teacher's occupancy to ``loss`` (``init_from`` the stage-1 model);
* ``also`` / ``uno``: another ``build_model`` (generic voxel backbone) and query / ray losses;
* ``bev_seg`` / ``occ_pred``: ``build_model`` wraps RollsNet with the downstream head
  (``init_from`` a stage-1/2 checkpoint, optional frozen backbone), cross-entropy losses.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..config import from_dict
from ..errors import RollsError
from ..grid import GridSpec
from ..model import RollsNet, stage1_losses


def model_inputs(batch: dict, input_key: str) -> tuple[torch.Tensor, torch.Tensor, int]:
    """``(points [P, 5], batch_idx [P], B)`` of the ``radar`` or ``lidar`` input of a batch."""
    try:
        return batch[f"{input_key}_points"], batch[f"{input_key}_batch_idx"], int(batch["queries"].shape[0])
    except KeyError as exc:
        raise RollsError(f"batch has no {exc.args[0]!r} (model.input_key is {input_key!r})") from exc


class Objective:
    """Base class. ``Options`` is the dataclass of ``objective_options`` (None: takes none)."""

    Options: type | None = None

    def __init__(self, cfg, grid: GridSpec, dist):
        self.cfg, self.grid, self.dist = cfg, grid, dist
        self.options = self.check_options(cfg.objective_options)

    @classmethod
    def check_options(cls, options: dict):
        """``objective_options`` as ``cls.Options`` (``RollsError`` on unknown keys / bad values)."""
        if cls.Options is None:
            if options:
                raise RollsError(f"objective_options: objective takes none, got {sorted(options)}")
            return None
        return from_dict(cls.Options, options, "objective_options")

    def build_model(self) -> nn.Module:
        raise NotImplementedError

    def param_groups(self, model: nn.Module) -> list[dict]:
        """Optimizer parameter groups; a group's ``lr_scale`` (default 1) multiplies the
        schedule's learning rate for its parameters (e.g. a smaller rate for a pre-trained backbone)."""
        return [{"params": list(model.parameters()), "lr_scale": 1.0}]

    def loss(self, model: nn.Module, batch: dict) -> dict[str, torch.Tensor]:
        """Training loss of one batch: ``{"loss": scalar to minimise, <term>: scalar, ...}``."""
        raise NotImplementedError

    def val_sums(self, model: nn.Module, batch: dict) -> dict[str, torch.Tensor]:
        """Sums over one validation batch; summed over batches and processes, then
        :meth:`val_metrics` turns them into figures, so the result does not depend on batching."""
        raise NotImplementedError

    def val_metrics(self, sums: dict[str, float]) -> dict[str, float]:
        raise NotImplementedError


class Stage1(Objective):
    """The paper's stage 1: L = w1 L_height^1 + w2 L_height^2 + w3 L_occ on LiDAR pseudo labels.

    Validation figures (held-out frames): ``loss`` and its terms (global means), ``query_acc``
    (occupancy queries classified right at p = 0.5), ``occ_iou`` (IoU of occupied queries:
    TP / (TP + FP + FN)), ``height_mae`` / ``height1_mae`` (mean |height - LiDAR height| in m of
    head 2 / head 1 over the masked cells ``radar_mask & height_valid``).
    """

    def build_model(self) -> nn.Module:
        return RollsNet(self.cfg.model, self.grid)

    def height_mask(self, batch: dict) -> torch.Tensor:
        """``[B, X, Y]`` bool: the cells the height losses average over (paper's M)."""
        return batch["radar_mask"] & batch["height_valid"]

    def forward(self, model: nn.Module, batch: dict) -> dict:
        points, bidx, B = model_inputs(batch, self.cfg.model.input_key)
        return model(points, bidx, B, batch["queries"])

    def loss(self, model: nn.Module, batch: dict) -> dict[str, torch.Tensor]:
        w = self.cfg.loss
        t = stage1_losses(self.forward(model, batch), batch, w.w1, w.w2, w.w3)
        # Height terms are means over a per-process count of masked cells: rescale each to this
        # process's share of the global mean, so DDP's gradient average equals the global batch's.
        share = self.dist.share(self.height_mask(batch).sum())
        h1, h2 = t["height1"] * share, t["height2"] * share
        return {"loss": w.w1 * h1 + w.w2 * h2 + w.w3 * t["occ"], "height1": h1, "height2": h2, "occ": t["occ"]}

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
        w = self.cfg.loss
        cells, q = max(s["cells"], 1.0), max(s["queries"], 1.0)
        h1, h2, occ = s["sq1"] / cells, s["sq2"] / cells, s["bce"] / q
        return {"loss": w.w1 * h1 + w.w2 * h2 + w.w3 * occ, "height1": h1, "height2": h2, "occ": occ,
                "query_acc": s["correct"] / q, "occ_iou": s["tp"] / max(s["tp"] + s["fp"] + s["fn"], 1.0),
                "height_mae": s["abs2"] / cells, "height1_mae": s["abs1"] / cells}


# objective name -> class
OBJECTIVES: dict[str, type[Objective]] = {
    "stage1": Stage1,
}

# teacher, stage 2 and the ALSO / UnO baselines (rolls_core/train/objectives_occupancy.py)
from .objectives_occupancy import Also, Stage2, Teacher, Uno  # noqa: E402  (they subclass Stage1 above)

OBJECTIVES.update(teacher=Teacher, stage2=Stage2, also=Also, uno=Uno)

# downstream heads (rolls_core/train/objectives_downstream.py)
from .objectives_downstream import BevSeg, OccPred  # noqa: E402  (they subclass Objective above)

OBJECTIVES.update(bev_seg=BevSeg, occ_pred=OccPred)
