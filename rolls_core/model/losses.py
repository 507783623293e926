"""Stage-1 losses: L = w1 L_height^1 + w2 L_height^2 + w3 L_occ (paper eq. for stage 1)."""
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


def stage1_losses(out: dict, batch: dict, w1: float = 1.0, w2: float = 1.0, w3: float = 1.0,
                  mask_key: str | None = "radar_mask") -> dict[str, torch.Tensor]:
    """Losses of one batch. ``out`` is :meth:`RollsNet.forward` output (with queries); ``batch``
    the training batch of docs/contracts.md. Height losses average over cells with
    ``batch[mask_key] & height_valid`` (the paper's M, restricted to cells with a LiDAR
    label; ``mask_key=None`` uses ``height_valid`` alone, e.g. for the LiDAR-input teacher).
    Returns ``{"loss", "height1", "height2", "occ"}`` scalar tensors (``loss`` weighted)."""
    device = out["height1"].device
    valid = batch["height_valid"].to(device, torch.bool)
    mask = valid if mask_key is None else valid & batch[mask_key].to(device, torch.bool)
    target = batch["height_map"].to(device)
    h1 = masked_height_mse(out["height1"], target, mask)
    h2 = masked_height_mse(out["height2"], target, mask)
    logits = out["occ_logits"]
    occ = F.binary_cross_entropy_with_logits(logits, batch["query_labels"].to(device, logits.dtype))
    loss = w1 * h1 + w2 * h2 + w3 * occ
    return {"loss": loss, "height1": h1, "height2": h2, "occ": occ}
