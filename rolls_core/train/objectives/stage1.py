"""The paper's stage 1 objective (with the optional dense ray term), and the one function that
computes its loss terms."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ...errors import RollsError
from ...inference import OCCUPIED_FROM
from ...labels.rays import RAY_OCC, RAY_UNKNOWN
from ...model import RollsNet, stage1_losses, weighted_loss
from ...model.ray_loss import column_bce, column_samples, column_truth, ray_voxel_samples, weighted_bce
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
    """The paper's stage 1: L = w1 L_height^1 + w2 L_height^2 + w3 L_occ on LiDAR pseudo labels;
    with ``loss.supervision: rays`` also ``+ w_rays L_rays``, the importance-weighted BCE at
    voxels sampled every step from the batch's ``ray_labels`` (:mod:`rolls_core.model.ray_loss`).

    Validation figures (held-out frames): ``loss`` and its terms (global means), ``query_acc``
    (occupancy queries classified right at p = 0.5), ``occ_iou`` (IoU of occupied queries:
    TP / (TP + FP + FN)), ``height_mae`` / ``height1_mae`` (mean |height - LiDAR height| in m of
    head 2 / head 1 over the masked cells ``radar_mask & height_valid``); when the frames have
    ``ray_labels`` (either supervision), ``ray_bce`` (mean BCE over every observed voxel centre,
    the quantity L_rays estimates) and ``ray_iou`` (IoU of occupied at p = 0.5 over them).

    A subclass changes what is trained by overriding :meth:`terms` (more terms) and
    :meth:`loss_weights` (their weights); :meth:`loss` applies the weights, in one place.
    """

    def build_model(self) -> nn.Module:
        return RollsNet(self.cfg.model, self.grid)

    def height_mask(self, batch: dict) -> torch.Tensor:
        """``[B, X, Y]`` bool: the cells the height losses average over (paper's M)."""
        return batch["radar_mask"] & batch["height_valid"]

    @property
    def rays(self) -> bool:
        """``loss.supervision`` is ``rays``: the dense ray term is trained."""
        return self.cfg.loss.supervision == "rays"

    def ray_targets(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """This step's ``(points [B, S, 3], labels [B, S], weights [B, S])`` of the ray term,
        drawn afresh from ``batch["ray_labels"]`` (global torch RNG, seeded by the loop)."""
        if "ray_labels" not in batch:
            raise RollsError("loss.supervision rays: the batch has no ray_labels (a cache built before "
                             "ray labels existed); rebuild the cache with `rolls labels`")
        return ray_voxel_samples(batch["ray_labels"], self.grid.lower, self.grid.voxel, self.cfg.loss.rays)

    @property
    def columns(self) -> bool:
        """``loss.w_columns`` > 0 (with ray supervision): the column term is trained."""
        return self.rays and self.cfg.loss.w_columns > 0

    def column_targets(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """This step's ``(points [B, C * L, 3], labels [B, C], weights [B, C])`` of the column
        term, drawn afresh from ``batch["ray_labels"]``."""
        return column_samples(batch["ray_labels"], self.grid.lower, self.grid.voxel, self.cfg.loss.columns)

    @staticmethod
    def split_rays(out: dict, n: int, rays, columns=None) -> dict:
        """``out`` of a model run at ``n`` points followed by the ray samples, then the column
        samples: ``occ_logits`` keeps the first ``n``; ``ray_logits`` / ``ray_targets`` the ray
        samples, ``column_logits`` / ``column_targets`` the rest (each absent when None)."""
        logits, out = out["occ_logits"], {**out, "occ_logits": out["occ_logits"][:, :n]}
        if rays is not None:
            s = rays[0].shape[1]
            out.update(ray_logits=logits[:, n:n + s], ray_targets=rays)
            n += s
        if columns is not None:
            out.update(column_logits=logits[:, n:], column_targets=columns)
        return out

    def forward(self, model: nn.Module, batch: dict, rays: bool = True) -> dict:
        """The model at the queries (and, with ``rays`` and ray supervision, this step's ray
        samples and, with ``loss.w_columns``, its column samples)."""
        points, bidx, B = model_inputs(batch, self.cfg.model.input_key)
        queries = batch["queries"]
        extra = self.ray_targets(batch) if rays and self.rays else None
        cols = self.column_targets(batch) if rays and self.columns else None
        at = torch.cat([queries] + [t[0].to(queries.device) for t in (extra, cols) if t is not None], 1)
        return self.split_rays(model(points, bidx, B, at), queries.shape[1], extra, cols)

    def loss_weights(self) -> dict[str, float]:
        return {**stage1_weights(self.cfg.loss), **({"rays": self.cfg.loss.w_rays} if self.rays else {}),
                **({"columns": self.cfg.loss.w_columns} if self.columns else {})}

    def terms(self, out: dict, batch: dict) -> dict[str, torch.Tensor]:
        """Unweighted loss terms of one batch from the :meth:`forward` output."""
        t = stage1_terms(out, batch, self.height_mask(batch), self.dist)
        if "ray_logits" in out:
            _, labels, weights = out["ray_targets"]
            t["rays"] = weighted_bce(out["ray_logits"], labels.to(out["ray_logits"].device),
                                     weights.to(out["ray_logits"].device))
        if "column_logits" in out:
            _, labels, weights = out["column_targets"]
            dev = out["column_logits"].device
            t["columns"] = column_bce(out["column_logits"], labels.to(dev), weights.to(dev))
        return t

    def loss(self, model: nn.Module, batch: dict) -> dict[str, torch.Tensor]:
        t = self.terms(self.forward(model, batch), batch)
        return {"loss": weighted_loss(t, self.loss_weights()), **t}

    @torch.no_grad()
    def val_sums(self, model: nn.Module, batch: dict) -> dict[str, torch.Tensor]:
        out = self.forward(model, batch, rays=False)  # fixed queries: comparable across runs
        logits, labels = out["occ_logits"], batch["query_labels"] > 0.5
        pred = logits > 0
        m = self.height_mask(batch)
        target = batch["height_map"]
        e1 = (out["height1"] - target)[m]
        e2 = (out["height2"] - target)[m]
        bce = F.binary_cross_entropy_with_logits(logits, labels.to(logits.dtype), reduction="sum")
        sums = {"queries": torch.tensor(float(labels.numel())), "cells": m.sum().to(torch.float64),
                "tp": (pred & labels).sum(), "fp": (pred & ~labels).sum(), "fn": (~pred & labels).sum(),
                "correct": (pred == labels).sum(), "bce": bce, "sq1": (e1 * e1).sum(), "sq2": (e2 * e2).sum(),
                "abs1": e1.abs().sum(), "abs2": e2.abs().sum()}
        if "ray_labels" in batch:
            dense = getattr(model, "module", model).dense_logits(out["planes"], out.get("evidence"))
            sums.update(ray_sums(dense, batch["ray_labels"]))
            layers = torch.from_numpy(self.grid.layers_overlapping(*self.cfg.loss.columns.band))
            sums.update(column_sums(dense, batch["ray_labels"], layers))
        return sums

    def val_metrics(self, s: dict[str, float]) -> dict[str, float]:
        cells, q = max(s["cells"], 1.0), max(s["queries"], 1.0)
        t = {"height1": s["sq1"] / cells, "height2": s["sq2"] / cells, "occ": s["bce"] / q}
        weights = stage1_weights(self.cfg.loss)
        rays = {}
        if s.get("ray_voxels", 0) > 0:
            rays = {"ray_bce": s["ray_bce"] / s["ray_voxels"],
                    "ray_iou": s["ray_tp"] / max(s["ray_tp"] + s["ray_fp"] + s["ray_fn"], 1.0)}
            if self.rays:
                t["rays"], weights = rays["ray_bce"], {**weights, "rays": self.cfg.loss.w_rays}
        if s.get("columns", 0) > 0:
            p = s["col_tp"] / max(s["col_tp"] + s["col_fp"], 1.0)
            r = s["col_tp"] / max(s["col_tp"] + s["col_fn"], 1.0)
            rays.update(column_bce=s["col_bce"] / s["columns"], column_f1=2 * p * r / max(p + r, 1e-12))
            if self.columns:
                t["columns"], weights = rays["column_bce"], {**weights, "columns": self.cfg.loss.w_columns}
        return {"loss": weighted_loss(t, weights), **t,
                "query_acc": s["correct"] / q, "occ_iou": s["tp"] / max(s["tp"] + s["fp"] + s["fn"], 1.0),
                "height_mae": s["abs2"] / cells, "height1_mae": s["abs1"] / cells, **rays}


def ray_sums(dense_logits: torch.Tensor, ray_labels: torch.Tensor) -> dict[str, torch.Tensor]:
    """Validation sums of ``dense_logits [B, X, Y, Z]`` (every voxel centre) over the observed
    voxels of ``ray_labels [B, X, Y, Z]``: their count, BCE sum and TP / FP / FN at p = 0.5."""
    lab = ray_labels.to(dense_logits.device)
    obs = lab != RAY_UNKNOWN
    occ = (lab == RAY_OCC)[obs]
    logits = dense_logits[obs]
    pred = logits > 0
    return {"ray_voxels": obs.sum().to(torch.float64),
            "ray_bce": F.binary_cross_entropy_with_logits(logits, occ.to(logits.dtype), reduction="sum"),
            "ray_tp": (pred & occ).sum(), "ray_fp": (pred & ~occ).sum(), "ray_fn": (~pred & occ).sum()}


# the published grid's occupied threshold (Nav2's 65 on 0..100), as a logit
OCCUPIED_LOGIT = math.log(OCCUPIED_FROM / (100.0 - OCCUPIED_FROM))


def column_sums(dense_logits: torch.Tensor, ray_labels: torch.Tensor, layers: torch.Tensor) -> dict[str, torch.Tensor]:
    """Validation sums of the published grid's columns: over the decided columns of
    ``ray_labels [B, X, Y, Z]`` (:func:`~rolls_core.model.ray_loss.column_truth` over the band's
    ``layers [Z]``), their count, the BCE sum of each column's largest band logit of
    ``dense_logits [B, X, Y, Z]``, and TP / FP / FN with the column published occupied at p >= 0.65."""
    lab = ray_labels.to(dense_logits.device)
    layers = layers.to(dense_logits.device)
    obstacle, free = column_truth(lab, layers)
    decided = obstacle | free
    peak = dense_logits[..., layers].amax(-1)[decided]
    y = obstacle[decided]
    called = peak >= OCCUPIED_LOGIT
    return {"columns": decided.sum().to(torch.float64),
            "col_bce": F.binary_cross_entropy_with_logits(peak, y.to(peak.dtype), reduction="sum"),
            "col_tp": (called & y).sum(), "col_fp": (called & ~y).sum(), "col_fn": (~called & y).sum()}
