"""Height heads and the occupancy head.

The occupancy head fuses the three sampled plane features with learned per-plane,
per-channel weights ``a_p = softmax_p(theta)[p] in R^C`` (they do not depend on the sampled
features), ``f = sum_p a_p * T_p(q)``, and decodes ``f`` with an MLP. Because the sampling
(bilinear, a linear map of the plane) and the fusion are linear, the MLP's first layer
``W1 f + b1 = sum_p T'_p(q) + b1`` with ``T'_p = (W1 diag(a_p)) T_p``: the first layer can be
applied to the planes once (a 1x1 conv) and then sampled. That is what makes the dense
inference path (:meth:`OccupancyHead.project_planes`) exact, not an approximation.

``fusion: gated`` (:class:`~rolls_core.model.config.ModelConfig`) scales the FV and SV terms of
that first layer per BEV column and hidden channel: ``h = P_bev + b1 + G * (P_fv + P_sv)`` with
``G = 2 sigmoid(conv1x1(T_BEV))`` ``[B, H, X', Y']``, sampled at the query's (x, y) like T_BEV (the
dense path upsamples it with the same bilinear weights). FV and SV are constant along x and y, so
under a sum a feature of one object in them reaches every voxel of its row; the gate lets the BEV
plane switch that off in the columns it holds empty. The conv starts at zero (G = 1), so a sum
network loaded into a gated one (``init_from``) is the same function until it trains.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class HeightHead(nn.Module):
    """1x1 conv + ReLU (the paper's sigma): ``[B, C, X', Y'] -> [B, X, Y]`` height above the grid
    floor (m); bilinearly upsampled to the grid when the plane is coarser."""

    def __init__(self, c_in: int, bev_shape: tuple[int, int], bias_init: float):
        super().__init__()
        self.conv = nn.Conv2d(c_in, 1, 1)
        nn.init.constant_(self.conv.bias, bias_init)
        self.bev_shape = tuple(bev_shape)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv(x)
        if tuple(h.shape[-2:]) != self.bev_shape:
            h = F.interpolate(h, size=self.bev_shape, mode="bilinear", align_corners=False)
        return torch.relu(h)[:, 0]


def sample_plane(plane: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Bilinear sample of ``plane [B, C, H, W]`` at normalised coordinates ``u`` (along H) and
    ``v`` (along W), both ``[B, Q]`` in [-1, 1] (align_corners=False, border padding) -> ``[B, Q, C]``."""
    grid = torch.stack([v, u], dim=-1)[:, :, None, :]  # grid_sample wants (W coord, H coord)
    out = F.grid_sample(plane, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[..., 0].transpose(1, 2)


class OccupancyHead(nn.Module):
    """Sample T_BEV, T_FV, T_SV at queries, fuse, decode an occupancy logit.

    ``forward(planes, qn [B, Q, 3])`` with ``qn`` the queries normalised to [-1, 1] per axis
    (``GridSpec.normalize``) returns logits ``[B, Q]``.
    """

    def __init__(self, c: int, hidden: tuple[int, ...], gated: bool = False):
        super().__init__()
        self.plane_logits = nn.Parameter(torch.zeros(3, c))  # equal weights 1/3 at init
        dims = (c, *(int(h) for h in hidden))
        self.first = nn.Linear(dims[0], dims[1])
        self.gate = None
        if gated:  # module docstring: G = 2 sigmoid(conv(T_BEV)), 1 at init
            self.gate = nn.Conv2d(c, dims[1], 1)
            nn.init.zeros_(self.gate.weight)
            nn.init.zeros_(self.gate.bias)
        rest: list[nn.Module] = []
        for a, b in zip(dims[1:-1], dims[2:]):
            rest += [nn.ReLU(inplace=True), nn.Linear(a, b)]
        rest += [nn.ReLU(inplace=True), nn.Linear(dims[-1], 1)]
        self.rest = nn.Sequential(*rest)

    def plane_weights(self) -> torch.Tensor:
        """``[3, C]`` fusion weights of (BEV, FV, SV), summing to 1 per channel."""
        return torch.softmax(self.plane_logits, dim=0)

    def fuse(self, planes: dict[str, torch.Tensor], qn: torch.Tensor) -> torch.Tensor:
        """The fused feature ``[B, Q, C]`` at normalised queries ``qn [B, Q, 3]``."""
        x, y, z = qn.unbind(-1)
        a = self.plane_weights()
        return (a[0] * sample_plane(planes["bev"], x, y) + a[1] * sample_plane(planes["fv"], y, z)
                + a[2] * sample_plane(planes["sv"], x, z))

    def gate_map(self, planes: dict[str, torch.Tensor]) -> torch.Tensor | None:
        """``G [B, H, X', Y']`` at the BEV plane's resolution, or None for a sum fusion."""
        return None if self.gate is None else 2.0 * torch.sigmoid(self.gate(planes["bev"]))

    def hidden(self, planes: dict[str, torch.Tensor], qn: torch.Tensor) -> torch.Tensor:
        """First-layer pre-activations ``[B, Q, H]`` at normalised queries ``qn [B, Q, 3]``."""
        if self.gate is None:
            return self.first(self.fuse(planes, qn))
        x, y, z = qn.unbind(-1)
        a = self.plane_weights()
        rows = a[1] * sample_plane(planes["fv"], y, z) + a[2] * sample_plane(planes["sv"], x, z)
        gate = sample_plane(self.gate_map(planes), x, y)  # [B, Q, H]
        return self.first(a[0] * sample_plane(planes["bev"], x, y)) + gate * (rows @ self.first.weight.t())

    def forward(self, planes: dict[str, torch.Tensor], qn: torch.Tensor) -> torch.Tensor:
        return self.rest(self.hidden(planes, qn))[..., 0]

    def project_planes(self, planes: dict[str, torch.Tensor], shape: tuple[int, int, int]):
        """The first MLP layer applied to each plane, at grid resolution, in the layouts the
        dense path wants (y innermost): ``(P_bev [B, X, H, Y], P_fv [B, Z, H, Y], P_sv [B, X, Z, H])``,
        bias not included. The first-layer pre-activation at voxel (i, j, k) is
        ``P_bev[:, i, :, j] + P_fv[:, k, :, j] + P_sv[:, i, k] + first.bias``: voxel centres sit on
        plane pixel centres, where bilinear sampling is the pixel value. Coarser planes are first
        upsampled with the bilinear weights grid_sample would use (border clamping included),
        which commutes with the (linear) projection."""
        X, Y, Z = shape
        a = self.plane_weights()
        W = self.first.weight[None] * a[:, None, :]  # [3, H, C]: per-plane first layer
        grid_planes = {}
        for p, size in (("bev", (X, Y)), ("fv", (Y, Z)), ("sv", (X, Z))):
            t = planes[p]
            if tuple(t.shape[-2:]) != size:
                t = F.interpolate(t, size=size, mode="bilinear", align_corners=False)
            grid_planes[p] = t
        pb = torch.matmul(W[0], grid_planes["bev"].transpose(1, 2))  # [B, C, X, Y] -> [B, X, H, Y]
        pf = torch.matmul(W[1], grid_planes["fv"].permute(0, 3, 1, 2))  # [B, C, Y, Z] -> [B, Z, H, Y]
        ps = torch.matmul(grid_planes["sv"].permute(0, 2, 3, 1), W[2].t())  # [B, C, X, Z] -> [B, X, Z, H]
        return pb, pf, ps

    def dense_gate(self, planes: dict[str, torch.Tensor], shape: tuple[int, int, int]) -> torch.Tensor | None:
        """``G [B, X, H, Y]`` at grid resolution (the layout of ``P_bev``), or None for a sum
        fusion; upsampled like the planes of :meth:`project_planes`."""
        g = self.gate_map(planes)
        if g is None:
            return None
        X, Y, _ = shape
        if tuple(g.shape[-2:]) != (X, Y):
            g = F.interpolate(g, size=(X, Y), mode="bilinear", align_corners=False)
        return g.transpose(1, 2).contiguous()  # [B, H, X, Y] -> [B, X, H, Y], rows of Y contiguous

    def dense_hidden(self, planes: dict[str, torch.Tensor], shape: tuple[int, int, int]) -> torch.Tensor:
        """First-layer pre-activations at every voxel centre, ``[B, X, Z, H, Y]`` (bias and gate
        included): the reference the fast paths compute slab by slab."""
        pb, pf, ps = self.project_planes(planes, shape)  # [B,X,H,Y], [B,Z,H,Y], [B,X,Z,H]
        gate = self.dense_gate(planes, shape)
        if gate is None:
            return pb[:, :, None] + pf[:, None] + (ps + self.first.bias)[..., None]
        return (pf[:, None] + ps[..., None]) * gate[:, :, None] + (pb + self.first.bias[:, None])[:, :, None]

    def decode_hidden(self, h: torch.Tensor) -> torch.Tensor:
        """First-layer pre-activations ``[..., H]`` -> logits ``[...]`` (rest of the MLP)."""
        return self.rest(h)[..., 0]


class RadarEvidence(nn.Module):
    """Per-voxel occupancy-logit offset from the input points' own voxels
    (``ModelConfig.evidence_reach``): ``sum_{d=-r..r} (a_d + b_d x_i) log(1 + n(i, j, k + d))``,
    n the points per voxel, x_i the voxel's x across the grid in [0, 1]. The three planes pool a
    return into cells that span the grid along one axis; this term keeps its voxel. Weights start
    at 0, so the network is unchanged until it trains.

    ``forward(idx [P, 3], batch [P], batch_size)`` (the encoder's in-grid voxel indices and batch
    ids) -> ``[B, X, Y, Z]`` offsets, 0 in columns without a point."""

    def __init__(self, reach: int, shape: tuple[int, int, int]):
        super().__init__()
        self.reach, self.shape = int(reach), tuple(int(n) for n in shape)
        self.weight = nn.Parameter(torch.zeros(2, 1, 2 * self.reach + 1))  # conv1d: (a, b) x offsets d
        X = self.shape[0]
        self.register_buffer("xs", (torch.arange(X, dtype=torch.float32) + 0.5) / X, persistent=False)

    def columns(self, idx: torch.Tensor, batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The columns holding a point, ``(flat (b, i, j) index [M], offsets [M, Z])``: what
        :meth:`forward` writes into the zero volume (the Predictor adds them in place)."""
        X, Y, Z = self.shape
        column = (batch * X + idx[:, 0]) * Y + idx[:, 1]  # [P] flat (b, i, j)
        cols, inverse = torch.unique(column, return_inverse=True)  # [M] columns holding a point
        counts = self.weight.new_zeros(cols.numel() * Z)
        counts.index_add_(0, inverse * Z + idx[:, 2], torch.ones_like(counts[:1]).expand(idx.shape[0]))
        ab = F.conv1d(torch.log1p(counts).view(-1, 1, Z), self.weight, padding=self.reach)  # [M, 2, Z]
        return cols, ab[:, 0] + ab[:, 1] * self.xs[(cols // Y) % X][:, None]

    def forward(self, idx: torch.Tensor, batch: torch.Tensor, batch_size: int) -> torch.Tensor:
        X, Y, Z = self.shape
        out = self.weight.new_zeros(batch_size * X * Y, Z)
        if idx.shape[0]:
            cols, values = self.columns(idx, batch)
            out = out.index_copy(0, cols, values)
        return out.view(batch_size, X, Y, Z)
