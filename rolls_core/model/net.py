"""RollsNet: the 4D-ROLLS occupancy network (paper section III.B)."""
from __future__ import annotations

import torch
from torch import nn

from ..errors import RollsError
from ..grid import GridSpec
from .backbone import PlaneUNet
from .config import ModelConfig
from .encoder import PLANES, TPVEncoder
from .heads import HeightHead, OccupancyHead


class RollsNet(nn.Module):
    """TPV encoder -> per-plane 2D encoder-decoder -> height heads and occupancy head.

    ``forward(points [P, 5], batch_idx [P], batch_size, queries [B, Q, 3] | None)`` (grid frame,
    metres) returns a dict:

    * ``height1 [B, X, Y]``: 1x1 conv + ReLU on F_BEV, height above the grid floor (m);
    * ``height2 [B, X, Y]``: 1x1 conv + ReLU on the decoded T_BEV (deep supervision);
    * ``planes``: ``{"bev": T_BEV [B, c, X', Y'], "fv": T_FV [B, c, Y', Z], "sv": T_SV [B, c, X', Z]}``
      with ``c = tpv_channels`` (plane conventions in :mod:`rolls_core.model.encoder`);
    * ``enc_planes``: the encoder planes F_BEV, F_FV, F_SV;
    * ``occ_logits [B, Q]`` when queries are given (sigmoid -> occupancy probability).
    """

    def __init__(self, cfg: ModelConfig, grid: GridSpec):
        super().__init__()
        X, Y, Z = grid.shape
        s = int(cfg.plane_stride)
        if X % s or Y % s:
            raise RollsError(f"model.plane_stride {s} must divide the grid's X and Y ({X} x {Y})")
        self.cfg, self.grid = cfg, grid
        self.encoder = TPVEncoder(cfg, grid)
        self.backbones = nn.ModuleDict({p: PlaneUNet(cfg.plane_channels, cfg.backbone_channels, cfg.tpv_channels)
                                        for p in PLANES})
        self.height1 = HeightHead(cfg.plane_channels, (X, Y), cfg.height_bias_init)
        self.height2 = HeightHead(cfg.tpv_channels, (X, Y), cfg.height_bias_init)
        self.occ_head = OccupancyHead(cfg.tpv_channels, cfg.occ_hidden, gated=cfg.fusion == "gated")
        self.register_buffer("lower", torch.tensor(grid.lower, dtype=torch.float32), persistent=False)
        self.register_buffer("extent", torch.tensor(grid.upper - grid.lower, dtype=torch.float32), persistent=False)

    def normalize(self, queries: torch.Tensor) -> torch.Tensor:
        """Metric ``[..., 3]`` grid-frame positions -> [-1, 1] per axis (``GridSpec.normalize``)."""
        return 2.0 * (queries - self.lower) / self.extent - 1.0

    def encode(self, points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int) -> dict:
        """Everything but the occupancy head: ``enc_planes``, ``planes``, ``height1``, ``height2``."""
        enc = self.encoder(points, batch_idx, batch_size)
        planes = {p: self.backbones[p](enc[p]) for p in PLANES}
        return {"enc_planes": enc, "planes": planes,
                "height1": self.height1(enc["bev"]), "height2": self.height2(planes["bev"])}

    def forward(self, points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int,
                queries: torch.Tensor | None = None) -> dict:
        out = self.encode(points, batch_idx, batch_size)
        if queries is not None:
            out["occ_logits"] = self.occ_head(out["planes"], self.normalize(queries.to(self.lower.device)))
        return out

    def forward_batch(self, batch: dict, with_queries: bool = True) -> dict:
        """Run on a training batch (docs/contracts.md), reading the ``cfg.input_key`` points
        (``radar_points`` / ``lidar_points`` and their ``*_batch_idx``)."""
        key = self.cfg.input_key
        try:
            points, bidx = batch[f"{key}_points"], batch[f"{key}_batch_idx"]
        except KeyError as exc:
            raise RollsError(f"batch has no {exc.args[0]!r} (model input_key is {key!r})") from exc
        B = int(batch["queries"].shape[0]) if "queries" in batch else int(batch["height_map"].shape[0])
        return self.forward(points, bidx, B, batch["queries"] if with_queries else None)

    def dense_logits(self, planes: dict[str, torch.Tensor]) -> torch.Tensor:
        """Occupancy logits at every voxel centre ``[B, X, Y, Z]`` via the plane-projected first
        layer (exact; see :mod:`rolls_core.model.heads`)."""
        h = self.occ_head.dense_hidden(planes, self.grid.shape)  # [B, X, Z, H, Y]
        return self.occ_head.decode_hidden(h.permute(0, 1, 4, 2, 3))  # [B, X, Y, Z, H] -> [B, X, Y, Z]
