"""TPV sparse encoder (paper III.B, after PointOcc): point-wise MLP -> voxel max pooling ->
spatial group pooling to the three tri-perspective-view planes.

Plane conventions, in grid index order (:mod:`rolls_core.grid`), with ``s = plane_stride``,
``X' = X / s`` and ``Y' = Y / s``:

* ``F_BEV [B, C, X', Y']`` bird's eye view (the xy plane), z collapsed;
* ``F_FV  [B, C, Y', Z]`` front view (the yz plane, seen along x), x collapsed;
* ``F_SV  [B, C, X', Z]`` side view (the xz plane, seen along y), y collapsed.

Each plane spans the whole grid, so a metric point maps to the same normalised coordinate
(``GridSpec.normalize``) on every plane it projects to.
"""
from __future__ import annotations

import torch
from torch import nn

from ..grid import GridSpec
from .config import ModelConfig

PLANES = ("bev", "fv", "sv")
AGE_SCALE_S = 0.5  # ages (s) enter the point MLP divided by this: the oldest scan kept is at about 1



def point_mlp(c_in: int, widths) -> tuple[nn.Sequential, int]:
    """The point-wise MLP (Linear + ReLU per width) of the sparse encoders; returns it and its
    output width."""
    layers = []
    for c in widths:
        layers += [nn.Linear(c_in, int(c)), nn.ReLU(inplace=True)]
        c_in = int(c)
    return nn.Sequential(*layers), c_in

class TPVEncoder(nn.Module):
    """Points ``[P, 5]`` (x y z power doppler, grid frame) -> planes ``F_BEV``, ``F_FV``, ``F_SV``.

    Per point the MLP sees 8 inputs: xyz normalised to [-1, 1] over the grid, the position
    inside its voxel in [-1, 1)^3, and the two features divided by ``feature_scale``; with
    ``age_feature`` a 9th, the age (column 6 of ``[P, 6]`` points; 0 for ``[P, 5]``) divided by
    :data:`AGE_SCALE_S`. The MLP ends in ReLU, so features are >= 0 and an empty plane cell is exactly 0.

    Voxel max pooling followed by group max pooling along the collapsed axis is the max over
    the points of each (plane cell, group): max of maxes is the max. So both are one
    vectorised ``scatter_reduce('amax')`` from points to (batch, group, channel, cell),
    with the same result as building the sparse voxel tensor first and no 3D tensor at all.
    The G groups of a plane are concatenated (C * G channels) and a 1x1 conv (Linear + ReLU)
    makes ``plane_channels`` (PointOcc's spatial group pooling). The planes come out in
    ``torch.channels_last`` memory format (NHWC), which oneDNN's convolutions prefer on CPU, and
    the backbone keeps it. The conv runs sparsely, on the
    occupied cells only: an empty cell's input is 0, so its output is the constant
    ``ReLU(bias)``, written once; no dense ``[B, G*C, H, W]`` tensor is ever built.

    Points outside the grid (or with non-finite values) are dropped here.
    """

    def __init__(self, cfg: ModelConfig, grid: GridSpec):
        super().__init__()
        self.grid = grid
        self.stride = int(cfg.plane_stride)
        X, Y, Z = grid.shape
        s = self.stride
        self.plane_shapes = {"bev": (X // s, Y // s), "fv": (Y // s, Z), "sv": (X // s, Z)}
        self.groups = {"bev": int(cfg.pool_groups[0]), "fv": int(cfg.pool_groups[1]), "sv": int(cfg.pool_groups[2])}
        # a group can't be finer than one voxel along the collapsed axis
        for p, n in zip(PLANES, (Z, X, Y)):
            self.groups[p] = min(self.groups[p], n)
        self.age_feature = bool(cfg.age_feature)
        self.point_mlp, c_in = point_mlp(8 + self.age_feature, cfg.point_channels)
        self.channels = c_in
        self.compress = nn.ModuleDict({p: nn.Linear(c_in * self.groups[p], cfg.plane_channels) for p in PLANES})
        # voxel indices in float64, as GridSpec.point_to_index computes them (float32 puts
        # points within 1e-7 of a voxel face into the wrong voxel)
        self.register_buffer("lower", torch.tensor(grid.lower, dtype=torch.float64), persistent=False)
        self.register_buffer("voxel", torch.tensor(grid.voxel, dtype=torch.float64), persistent=False)
        self.register_buffer("norm_scale", 2.0 / torch.tensor(grid.shape, dtype=torch.float32), persistent=False)
        self.register_buffer("feature_scale", torch.tensor(cfg.feature_scale, dtype=torch.float32), persistent=False)

    def point_features(self, points: torch.Tensor, batch_idx: torch.Tensor):
        """Drop points outside the grid; return ``(features [P', 8 or 9], voxel index [P', 3], batch [P'])``."""
        points = points.to(self.lower.device, torch.float32)
        batch_idx = batch_idx.to(self.lower.device, torch.int64)
        u64 = (points[:, :3].double() - self.lower) / self.voxel  # position in voxel units
        idx = torch.floor(u64)
        # column-wise compares: a reduction over a dim of 3 costs more than the six compares;
        # NaN / inf in xyz fail them, in power / doppler the finite check on their sum
        X, Y, Z = self.grid.shape
        ix, iy, iz = idx.unbind(1)
        keep = ((ix >= 0) & (ix < X) & (iy >= 0) & (iy < Y) & (iz >= 0) & (iz < Z)
                & torch.isfinite(points[:, 3] + points[:, 4]))
        if not bool(keep.all()):
            sel = keep.nonzero()[:, 0]
            points, u64, idx, batch_idx = (t.index_select(0, sel) for t in (points, u64, idx, batch_idx))
        u, fidx = u64.float(), idx.float()  # float32 is exact enough once the index is known
        parts = [u * self.norm_scale - 1.0, 2.0 * (u - fidx) - 1.0, points[:, 3:5] / self.feature_scale]
        if self.age_feature:
            parts.append(points[:, 5:6] / AGE_SCALE_S if points.shape[1] > 5 else points.new_zeros(len(points), 1))
        feats = torch.cat(parts, dim=1)
        return feats, idx.to(torch.int64), batch_idx

    def forward(self, points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int) -> dict[str, torch.Tensor]:
        """``points [P, 5]``, ``batch_idx [P]`` (0..B-1) -> ``{"bev": F_BEV, "fv": F_FV, "sv": F_SV}``
        with the shapes of the module docstring (``C = plane_channels``)."""
        feats, idx, b = self.point_features(points, batch_idx)
        f = self.point_mlp(feats)  # [P', C] >= 0
        X, Y, Z = self.grid.shape
        s, C = self.stride, self.channels
        ix, iy, iz = idx[:, 0], idx[:, 1], idx[:, 2]
        cells = {"bev": (ix // s, iy // s, iz * self.groups["bev"] // Z),
                 "fv": (iy // s, iz, ix * self.groups["fv"] // X),
                 "sv": (ix // s, iz, iy * self.groups["sv"] // Y)}
        out = {}
        for p in PLANES:
            H, W = self.plane_shapes[p]
            G = self.groups[p]
            h, w, g = cells[p]
            cell = (b * H + h) * W + w  # [P'] flat plane cell
            # occupied cells and each point's rank among them, by a dense mask (cheaper than a sort)
            seen = torch.zeros(batch_size * H * W, dtype=torch.bool, device=f.device)
            seen[cell] = True
            occupied = seen.nonzero()[:, 0]  # [M]
            rank = torch.empty(batch_size * H * W, dtype=torch.int64, device=f.device)
            rank[occupied] = torch.arange(occupied.numel(), device=f.device)
            row = rank[cell] * G + g  # (occupied cell, group) of each point
            pooled = f.new_zeros(occupied.numel() * G, C)
            pooled.scatter_reduce_(0, row[:, None].expand(-1, C), f, reduce="amax", include_self=True)
            lin = self.compress[p]
            values = torch.relu(lin(pooled.view(-1, G * C)))  # [M, plane_channels]
            empty = torch.relu(lin.bias).expand(batch_size * H * W, -1)
            plane = empty.index_copy(0, occupied, values)  # [B*H*W, C']
            # [B, C', H, W] in channels_last memory, no copy: the 2D convs run ~20% faster on it
            out[p] = plane.view(batch_size, H, W, -1).permute(0, 3, 1, 2)
        return out
