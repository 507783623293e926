"""RollsNet: the 4D-ROLLS occupancy network (paper section III.B)."""
from __future__ import annotations

import torch
from torch import nn

from ..errors import RollsError
from ..grid import GridSpec
from .backbone import PlaneUNet
from .config import ModelConfig
from .encoder import PLANES, TPVEncoder
from .heads import HeightHead, OccupancyHead, RadarEvidence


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
        self.evidence = RadarEvidence(cfg.evidence_reach, grid.shape) if cfg.evidence_reach else None
        self.register_buffer("lower", torch.tensor(grid.lower, dtype=torch.float32), persistent=False)
        self.register_buffer("extent", torch.tensor(grid.upper - grid.lower, dtype=torch.float32), persistent=False)

    def normalize(self, queries: torch.Tensor) -> torch.Tensor:
        """Metric ``[..., 3]`` grid-frame positions -> [-1, 1] per axis (``GridSpec.normalize``)."""
        return 2.0 * (queries - self.lower) / self.extent - 1.0

    def encode(self, points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int) -> dict:
        """Everything but the occupancy head: ``enc_planes``, ``planes``, ``height1``, ``height2``,
        and with ``evidence_reach`` the per-voxel logit offsets ``evidence [B, X, Y, Z]``."""
        enc = self.encoder(points, batch_idx, batch_size)
        planes = {p: self.backbones[p](enc[p]) for p in PLANES}
        out = {"enc_planes": enc, "planes": planes,
               "height1": self.height1(enc["bev"]), "height2": self.height2(planes["bev"])}
        if self.evidence is not None:
            out["evidence"] = self.evidence_volume(points, batch_idx, batch_size)
        return out

    def evidence_volume(self, points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int) -> torch.Tensor | None:
        """``[B, X, Y, Z]`` logit offsets of :class:`~rolls_core.model.heads.RadarEvidence` (None
        without the term), over the points the encoder keeps."""
        if self.evidence is None:
            return None
        _, idx, b = self.encoder.point_features(points, batch_idx)
        return self.evidence(idx, b, batch_size)

    def forward(self, points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int,
                queries: torch.Tensor | None = None) -> dict:
        out = self.encode(points, batch_idx, batch_size)
        if queries is not None:
            q = queries.to(self.lower.device)
            out["occ_logits"] = self.occ_head(out["planes"], self.normalize(q))
            if "evidence" in out:  # each query takes its voxel's offset (grid faces clamped inwards)
                out["occ_logits"] = out["occ_logits"] + self.query_evidence(out["evidence"], q)
        return out

    def add_evidence(self, logits: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Add the evidence term of one frame's ``points`` to its ``logits [X, Y, Z]`` (any
        strides) in place, in the columns holding a point only; returns ``logits``."""
        if self.evidence is not None:
            _, idx, _ = self.encoder.point_features(points, points.new_zeros(points.shape[0], dtype=torch.int64))
            if idx.shape[0]:
                cols, values = self.evidence.columns(idx, torch.zeros_like(idx[:, 0]))
                Y = logits.shape[1]
                logits.index_put_((cols // Y, cols % Y), values.to(logits.dtype), accumulate=True)
        return logits

    def query_evidence(self, evidence: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """``evidence [B, X, Y, Z]`` at the voxels of ``queries [B, Q, 3]`` (metres) -> ``[B, Q]``."""
        B, X, Y, Z = evidence.shape
        shape = torch.tensor([X, Y, Z], device=queries.device)
        ijk = torch.floor((queries - self.lower) / self.extent * shape).long()
        ijk = torch.minimum(torch.clamp(ijk, min=0), shape - 1)
        flat = ((ijk[..., 0] * Y + ijk[..., 1]) * Z + ijk[..., 2])  # [B, Q]
        return torch.gather(evidence.reshape(B, -1), 1, flat)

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

    def dense_logits(self, planes: dict[str, torch.Tensor], evidence: torch.Tensor | None = None) -> torch.Tensor:
        """Occupancy logits at every voxel centre ``[B, X, Y, Z]`` via the plane-projected first
        layer (exact; see :mod:`rolls_core.model.heads`), plus ``evidence`` (``encode``'s) if given."""
        h = self.occ_head.dense_hidden(planes, self.grid.shape)  # [B, X, Z, H, Y]
        logits = self.occ_head.decode_hidden(h.permute(0, 1, 4, 2, 3))  # [B, X, Y, Z, H] -> [B, X, Y, Z]
        return logits if evidence is None else logits + evidence
