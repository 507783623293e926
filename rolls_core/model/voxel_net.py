"""The generic voxel network of the ``also_*`` / ``uno_*`` baselines (not the TPV net).

Both ALSO and UnO pair a voxel backbone with an implicit decoder evaluated at query points;
this is a small CPU-sized version of that pattern, the same for all four baselines so they
differ only in their input sensor and their supervision (queries vs ray samples):

1. voxel feature encoding (PointPillars / VoxelNet style): a point-wise MLP on the same 8
   inputs as the TPV encoder (xyz normalised over the grid, position in the voxel, the two
   features scaled), max pooled per voxel ``[B, C, X, Y, Z]`` (kept sparse);
2. a BEV "height as channels" projection: the Z voxel features of a column are concatenated
   and mapped by a linear layer to ``bev_channels`` (computed sparsely as the sum over the
   occupied voxels of ``W_z f_voxel``, which equals the dense linear since empty voxels are 0);
3. a 2D encoder-decoder on the BEV map (:class:`~rolls_core.model.backbone.PlaneUNet`);
4. an implicit decoder: an MLP on the bilinearly sampled BEV feature at the query's xy and a
   Fourier encoding of its z -> occupancy logit (the way UnO's decoder conditions on the query).

Dense occupancy (:meth:`VoxelOccNet.dense_logits`) is exact and cheap: voxel centres sit on
BEV pixel centres, so the first decoder layer is ``W_f F[x, y] + W_z enc(z) + b``, a broadcast
sum of a ``[X, Y, H]`` and a ``[Z, H]`` term.

Checkpoints: the network is saved by the training loop like RollsNet, with ``stage`` =
``also`` / ``uno`` (the objective) and ``model_config`` = the run's :class:`ModelConfig`
(``input_key`` and ``feature_scale`` are used here, its TPV sizes are not); the voxel-network
sizes are the run's ``objective_options.network`` (in ``extra.train_config``), which
:func:`load_baseline` reads back.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..errors import RollsError
from ..grid import GridSpec
from .backbone import PlaneUNet
from .config import ModelConfig
from .encoder import point_mlp
from .heads import sample_plane

BASELINE_STAGES = ("also", "uno")


@dataclass
class VoxelNetConfig:
    """Sizes of :class:`VoxelOccNet` (``objective_options.network`` of the also / uno configs).

    Attributes:
        point_channels: widths of the point-wise MLP; the last is the voxel feature width C.
        bev_channels: width of the BEV map after the height-as-channels projection.
        backbone_channels: widths of the BEV encoder-decoder at strides 1, 2, 4, ...
        feature_channels: width of the decoded BEV feature F.
        decoder_hidden: hidden widths of the implicit decoder MLP.
        z_frequencies: M, Fourier frequencies of the z encoding ``[z, sin(2^m pi z), cos(2^m pi z)]``.
    """

    point_channels: tuple[int, ...] = (16,)
    bev_channels: int = 32
    backbone_channels: tuple[int, ...] = (16, 32, 64)
    feature_channels: int = 32
    decoder_hidden: tuple[int, ...] = (32, 32)
    z_frequencies: int = 3

    def __post_init__(self) -> None:
        for name in ("point_channels", "backbone_channels", "decoder_hidden"):
            setattr(self, name, tuple(int(c) for c in getattr(self, name)))
        self.validate()

    def validate(self) -> None:
        for name in ("point_channels", "backbone_channels", "decoder_hidden"):
            v = getattr(self, name)
            if not v or any(c < 1 for c in v):
                raise RollsError(f"network.{name} must be a non-empty list of positive widths, got {v!r}")
        if self.bev_channels < 1 or self.feature_channels < 1 or self.z_frequencies < 0:
            raise RollsError("network: bev_channels and feature_channels must be >= 1, z_frequencies >= 0")


class VoxelOccNet(nn.Module):
    """Voxel encoder -> BEV encoder-decoder -> implicit occupancy decoder (module docstring).

    ``forward(points [P, 5], batch_idx [P], batch_size, queries [B, Q, 3] | None)`` (grid frame,
    m) returns ``{"bev": F [B, c, X, Y], "occ_logits": [B, Q]}`` (the latter with queries).
    """

    def __init__(self, cfg: ModelConfig, arch: VoxelNetConfig, grid: GridSpec):
        super().__init__()
        self.cfg, self.arch, self.grid = cfg, arch, grid
        X, Y, Z = grid.shape
        self.point_mlp, c_in = point_mlp(8, arch.point_channels)
        self.voxel_channels = c_in
        # height-as-channels projection [Z*C] -> bev_channels, stored per z layer
        self.column_weight = nn.Parameter(torch.randn(Z, c_in, arch.bev_channels) / math.sqrt(Z * c_in))
        self.column_bias = nn.Parameter(torch.zeros(arch.bev_channels))
        self.backbone = PlaneUNet(arch.bev_channels, arch.backbone_channels, arch.feature_channels)
        z_dim = 1 + 2 * arch.z_frequencies
        dims = (arch.feature_channels + z_dim, *arch.decoder_hidden)
        dec: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            dec += [nn.Linear(a, b), nn.ReLU(inplace=True)]
        dec.append(nn.Linear(dims[-1], 1))
        self.decoder = nn.Sequential(*dec)
        self.register_buffer("lower", torch.tensor(grid.lower, dtype=torch.float32), persistent=False)
        self.register_buffer("extent", torch.tensor(grid.upper - grid.lower, dtype=torch.float32), persistent=False)
        self.register_buffer("lower64", torch.tensor(grid.lower, dtype=torch.float64), persistent=False)
        self.register_buffer("voxel64", torch.tensor(grid.voxel, dtype=torch.float64), persistent=False)
        self.register_buffer("feature_scale", torch.tensor(cfg.feature_scale, dtype=torch.float32), persistent=False)
        self.register_buffer("freqs", math.pi * 2.0 ** torch.arange(arch.z_frequencies, dtype=torch.float32),
                             persistent=False)

    def normalize(self, q: torch.Tensor) -> torch.Tensor:
        """Metric ``[..., 3]`` -> [-1, 1] per axis (``GridSpec.normalize``)."""
        return 2.0 * (q - self.lower) / self.extent - 1.0

    def z_encoding(self, zn: torch.Tensor) -> torch.Tensor:
        """``[...]`` normalised z -> ``[..., 1 + 2M]`` Fourier encoding."""
        a = zn[..., None] * self.freqs
        return torch.cat([zn[..., None], torch.sin(a), torch.cos(a)], dim=-1)

    def encode(self, points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int) -> torch.Tensor:
        """Points -> decoded BEV feature ``F [B, feature_channels, X, Y]``; points outside the grid
        or with non-finite values are dropped."""
        X, Y, Z = self.grid.shape
        points = points.to(self.lower.device, torch.float32)
        batch_idx = batch_idx.to(self.lower.device, torch.int64)
        u64 = (points[:, :3].double() - self.lower64) / self.voxel64
        idx = torch.floor(u64)
        ix, iy, iz = idx.unbind(1)
        keep = ((ix >= 0) & (ix < X) & (iy >= 0) & (iy < Y) & (iz >= 0) & (iz < Z)
                & torch.isfinite(points[:, 3] + points[:, 4]))
        sel = keep.nonzero()[:, 0]
        points, u64, idx, b = points[sel], u64[sel], idx[sel].to(torch.int64), batch_idx[sel]
        u, fidx = u64.float(), idx.float()
        shape = torch.tensor([X, Y, Z], dtype=torch.float32, device=u.device)
        feats = torch.cat([2.0 * u / shape - 1.0, 2.0 * (u - fidx) - 1.0, points[:, 3:5] / self.feature_scale], 1)
        f = self.point_mlp(feats)  # [P', C] >= 0
        C = self.voxel_channels
        voxel = ((b * X + idx[:, 0]) * Y + idx[:, 1]) * Z + idx[:, 2]
        occupied, inverse = torch.unique(voxel, return_inverse=True)  # [M] sorted voxel ids
        pooled = f.new_zeros(occupied.numel(), C).scatter_reduce_(
            0, inverse[:, None].expand(-1, C), f, reduce="amax", include_self=True)  # voxel max pooling
        k = occupied % Z
        column = occupied // Z  # (b, x, y) flat
        contrib = torch.bmm(pooled[:, None, :], self.column_weight[k])[:, 0]  # [M, bev]: W_z f_voxel
        bev = self.column_bias.new_zeros(batch_size * X * Y, self.arch.bev_channels)
        bev = bev.index_add(0, column, contrib) + self.column_bias
        bev = torch.relu(bev).view(batch_size, X, Y, -1).permute(0, 3, 1, 2).contiguous()
        return self.backbone(bev)

    def decode(self, bev: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """Logits ``[B, Q]`` at metric ``queries [B, Q, 3]`` from ``bev [B, c, X, Y]``."""
        qn = self.normalize(queries.to(bev.device, torch.float32))
        f = sample_plane(bev, qn[..., 0], qn[..., 1])  # [B, Q, c]
        return self.decoder(torch.cat([f, self.z_encoding(qn[..., 2])], dim=-1))[..., 0]

    def forward(self, points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int,
                queries: torch.Tensor | None = None) -> dict:
        bev = self.encode(points, batch_idx, batch_size)
        out = {"bev": bev}
        if queries is not None:
            out["occ_logits"] = self.decode(bev, queries)
        return out

    def dense_logits(self, bev: torch.Tensor) -> torch.Tensor:
        """Logits at every voxel centre ``[B, X, Y, Z]`` (exact; module docstring)."""
        X, Y, Z = self.grid.shape
        first = self.decoder[0]
        c = self.arch.feature_channels
        zc = torch.from_numpy(self.grid.axis_centers(2).astype(np.float32)).to(bev.device)
        zn = 2.0 * (zc - self.lower[2]) / self.extent[2] - 1.0
        pz = self.z_encoding(zn) @ first.weight[:, c:].t() + first.bias  # [Z, H]
        pf = bev.permute(0, 2, 3, 1) @ first.weight[:, :c].t()  # [B, X, Y, H]
        h = pf[:, :, :, None, :] + pz  # [B, X, Y, Z, H]
        return self.decoder[1:](h)[..., 0]


def load_baseline(ckpt, device: str = "cpu") -> VoxelOccNet:
    """The :class:`VoxelOccNet` of a loaded ``also`` / ``uno`` checkpoint, eval mode."""
    from ..config import from_dict

    if ckpt.stage not in BASELINE_STAGES:
        raise RollsError(f"{ckpt.path}: stage {ckpt.stage!r} is not a voxel baseline ({', '.join(BASELINE_STAGES)})")
    options = ((ckpt.extra or {}).get("train_config") or {}).get("objective_options") or {}
    arch = from_dict(VoxelNetConfig, options.get("network") or {}, f"{ckpt.path}: objective_options.network")
    model = VoxelOccNet(ckpt.model_config, arch, ckpt.grid)
    try:
        model.load_state_dict(ckpt.state_dict, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()
        raise RollsError(f"{ckpt.path}: weights do not fit the voxel network ({first[0] if first else exc})") from exc
    return model.to(device).eval()


@torch.inference_mode()
def occupancy_grid(model: VoxelOccNet, points) -> np.ndarray:
    """``[X, Y, Z]`` float32 occupancy probabilities of one frame's ``points [N, 5]`` (grid frame)."""
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 5:
        raise RollsError(f"occupancy_grid: points must be [N, 5], got shape {p.shape}")
    dev = model.lower.device
    pts = torch.from_numpy(np.ascontiguousarray(p, dtype=np.float32)).to(dev)
    bev = model.encode(pts, torch.zeros(pts.shape[0], dtype=torch.int64, device=dev), 1)
    return np.ascontiguousarray(torch.sigmoid(model.dense_logits(bev))[0].cpu().numpy())
