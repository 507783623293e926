"""Stage-1 losses: L = w1 L_height^1 + w2 L_height^2 + w3 L_occ (paper eq. for stage 1): the
unweighted terms (:func:`stage1_losses`) and the weighting (:func:`weighted_loss`)."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def masked_height_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``sum(M * (pred - target)^2) / sum(M)`` over ``[B, X, Y]``; 0 (with a zero gradient, no
    NaN) when the mask is empty. Cells outside the mask do not enter at all (``where``, so
    even a NaN target there is harmless)."""
    m = mask.to(torch.bool)
    sq = torch.where(m, (pred - target.to(pred.dtype)) ** 2, pred.new_zeros(()))
    return sq.sum() / m.sum().clamp(min=1).to(pred.dtype)


def stage1_losses(out: dict, batch: dict, mask: torch.Tensor) -> dict[str, torch.Tensor]:
    """Unweighted stage-1 terms of one batch. ``out`` is :meth:`RollsNet.forward` output (with
    queries); ``batch`` the training batch of docs/contracts.md. Height losses average over the
    cells of ``mask [B, X, Y]`` (the paper's M: ``radar_mask & height_valid`` for a radar model,
    ``height_valid`` for the LiDAR-input teacher). Returns ``{"height1", "height2", "occ"}``
    scalar tensors; :func:`weighted_loss` combines them."""
    device = out["height1"].device
    mask = mask.to(device, torch.bool)
    target = batch["height_map"].to(device)
    h1 = masked_height_mse(out["height1"], target, mask)
    h2 = masked_height_mse(out["height2"], target, mask)
    logits = out["occ_logits"]
    occ = F.binary_cross_entropy_with_logits(logits, batch["query_labels"].to(device, logits.dtype))
    return {"height1": h1, "height2": h2, "occ": occ}


def weighted_loss(terms: dict, weights: dict[str, float]):
    """``sum_k weights[k] * terms[k]`` over the keys of ``weights`` (tensors or floats): the one
    place a loss's weights are applied."""
    return sum(w * terms[k] for k, w in weights.items())
