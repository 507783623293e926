"""Downstream heads on the pre-trained occupancy network (paper section III.D).

For each BEV pixel an MLP scores the occupancy feature of every z layer, a softmax over z
turns the scores into weights that sum to one per pixel, and the weighted sum of the layer
features is the pixel's BEV feature (attention pooling over z). A U-Net
(:class:`~rolls_core.model.backbone.PlaneUNet`) maps the BEV feature map to the task output.

*Occupancy feature* of voxel (i, j, k): the hidden activation of the occupancy head's first
layer, ``relu(W1 f(i, j, k) + b1)`` with ``f`` the fused TPV feature (H = ``occ_hidden[0]``
channels). It is what the pre-trained occupancy decoder reads, and it is dense-cheap: by the
plane-projection algebra of :mod:`rolls_core.model.heads` the pre-activation is the broadcast
sum ``P_bev[i, :, j] + P_fv[k, :, j] + P_sv[i, k] + b1`` of three projected planes, which the
fast Predictor path already computes slab by slab (layout ``[x, z, h, y]``, y innermost). This
module keeps that layout: features are ``[B, X, Z, H, Y]``.

Tasks (label ids as in DESIGN.md section 4; id 0 means "nothing there"):

* ``bev_seg``: logits ``[B, K, X, Y]``, K = ``num_classes`` = 7: 0 empty column (no occupied
  voxel), 1 ground, 2 building/wall, 3 vehicle, 4 pedestrian, 5 vegetation, 6 pole; the label is
  the cache's ``bev_labels`` (class of the column's highest occupied non-ground voxel).
* ``occ_pred``: logits ``[B, K, X, Y, Z]`` with the same K ids, 0 meaning free. The U-Net emits
  ``Z * K`` channels per BEV pixel (channel ``k * Z + z``: class k at layer z); to that we add a
  per-voxel linear classifier of the voxel's own occupancy feature (``H -> K``), because the
  z-pooled BEV feature alone has lost where in the column things are, while the voxel feature
  knows whether the voxel is occupied. (The skip is ours; the paper does not say how its U-Net
  output becomes per-voxel.)
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..errors import RollsError
from ..grid import GridSpec
from .backbone import PlaneUNet
from .config import ModelConfig
from .net import RollsNet

TASKS = ("bev_seg", "occ_pred")
CLASS_NAMES = ("empty", "ground", "building", "vehicle", "pedestrian", "vegetation", "pole")
IGNORE_INDEX = 255  # occupied but unlabeled in occ_gt / bev_labels: no loss, not scored


@dataclass
class DownstreamConfig:
    """Sizes of one downstream head.

    Attributes:
        num_classes: K output classes, label ids 0..K-1 (id 0: empty column / free voxel).
        score_hidden: hidden widths of the z-scoring MLP (per voxel feature -> one score);
            empty: a linear score. A learned per-layer bias is added to each score so the
            weighting can prefer heights.
        unet_channels: widths of the U-Net (``PlaneUNet``) at strides 1, 2, 4, ...
        bev_stride: the BEV feature map is pooled from every ``bev_stride``-th voxel column in x
            and y (columns ``(s i, s j)``) and the U-Net runs at that resolution; its output is
            repeated over each ``s x s`` block of cells (nearest upsampling). 2 makes the head
            about 4x cheaper (the latency budget of the live node); 1 is full resolution.
        feature_norm: a BatchNorm over the H channels of the occupancy features before the head
            reads them (scoring, pooling, the ``occ_pred`` voxel classifier). A pre-trained
            backbone's features are ~15x larger than a fresh one's (std 1.2 vs 0.08 on held-out
            frames); the option makes the head blind to that scale. Measured (``make transfer``,
            5 seeds) it helped scratch a little and pre-trained runs not at all, so it is off
            (the paper's head) in the shipped configs; kept for other backbones and data.
    """

    num_classes: int = len(CLASS_NAMES)
    score_hidden: tuple[int, ...] = (8,)
    unet_channels: tuple[int, ...] = (16, 32, 64)
    bev_stride: int = 1
    feature_norm: bool = False

    def __post_init__(self) -> None:
        self.score_hidden = tuple(self.score_hidden)
        self.unet_channels = tuple(self.unet_channels)
        self.validate()

    def validate(self) -> None:
        if not 2 <= int(self.num_classes) <= 255:
            raise RollsError(f"head.num_classes must be in [2, 255], got {self.num_classes}")
        if any(int(c) < 1 for c in self.score_hidden):
            raise RollsError(f"head.score_hidden must hold positive widths, got {list(self.score_hidden)}")
        if not self.unet_channels or any(int(c) < 1 for c in self.unet_channels):
            raise RollsError(f"head.unet_channels must be a non-empty list of positive widths, "
                             f"got {list(self.unet_channels)}")
        if int(self.bev_stride) < 1:
            raise RollsError(f"head.bev_stride must be >= 1, got {self.bev_stride}")


def _channel_matmul(layer: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """``layer`` applied along the channel axis of ``x [..., C, Y]`` -> ``[..., C_out, Y]``."""
    return torch.matmul(layer.weight, x) + layer.bias[:, None]


class ZAttentionPool(nn.Module):
    """Attention pooling over z: ``features [..., Z, H, Y] -> (bev [..., H, Y], weights [..., Z, Y])``.

    ``score = MLP(feature) + layer_bias[z]`` per voxel, ``weights = softmax_z(score)`` (each BEV
    pixel's weights sum to one), ``bev = sum_z weights * feature``.
    """

    def __init__(self, channels: int, layers: int, hidden: tuple[int, ...]):
        super().__init__()
        dims = (int(channels), *(int(h) for h in hidden), 1)
        self.mlp = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.layer_bias = nn.Parameter(torch.zeros(int(layers)))

    def weights(self, features: torch.Tensor) -> torch.Tensor:
        """``[..., Z, Y]`` softmax weights over z of ``features [..., Z, H, Y]``."""
        x = features
        for layer in self.mlp[:-1]:
            x = torch.relu(_channel_matmul(layer, x))
        last = self.mlp[-1]
        # the output bias joins the per-layer bias: one add over [..., Z, Y] (this runs per frame in the node)
        score = torch.matmul(last.weight, x)[..., 0, :] + (self.layer_bias + last.bias)[:, None]
        return torch.softmax(score, dim=-2)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        w = self.weights(features)
        return (w[..., None, :] * features).sum(dim=-3), w

    def pool_channels_last(self, features: torch.Tensor) -> torch.Tensor:
        """The same pooling for ``features [N, Z, H]`` (one row per BEV pixel) -> ``[N, H]``: here
        the score MLP is one GEMM and the weighted sum one batched ``[1, Z] @ [Z, H]`` matmul,
        a handful of large ops (the fast Predictor path)."""
        x = features
        for layer in self.mlp[:-1]:
            x = torch.relu(torch.nn.functional.linear(x, layer.weight, layer.bias))
        last = self.mlp[-1]
        score = torch.matmul(x, last.weight[0]) + (self.layer_bias + last.bias)  # [N, Z]
        w = torch.softmax(score, dim=-1)
        return torch.bmm(w[:, None, :], features)[:, 0]


class DownstreamHead(nn.Module):
    """Z-attention pooling + U-Net for one task (module docstring).

    ``forward(features [B, X, Z, H, Y])`` returns logits ``[B, K, X, Y]`` (``bev_seg``) or
    ``[B, K, X, Y, Z]`` (``occ_pred``). With ``bev_stride`` s > 1 only the columns ``(s i, s j)``
    are pooled, into a ``[B, H, ceil(X / s), ceil(Y / s)]`` map.
    """

    def __init__(self, task: str, cfg: DownstreamConfig, feature_channels: int, grid: GridSpec):
        super().__init__()
        if task not in TASKS:
            raise RollsError(f"downstream head: task must be one of {TASKS}, got {task!r}")
        self.task, self.cfg = task, cfg
        X, Y, Z = grid.shape
        self.bev_shape, self.stride = (X, Y), int(cfg.bev_stride)
        K = int(cfg.num_classes)
        self.pool = ZAttentionPool(feature_channels, Z, cfg.score_hidden)
        self.unet = PlaneUNet(feature_channels, cfg.unet_channels, K if task == "bev_seg" else K * Z)
        self.voxel = nn.Linear(feature_channels, K) if task == "occ_pred" else None
        self.norm = nn.BatchNorm1d(feature_channels) if cfg.feature_norm else None

    def normalize(self, features: torch.Tensor) -> torch.Tensor:
        """``feature_norm`` on ``features [B, X, Z, H, Y]`` (identity without it)."""
        if self.norm is None:
            return features
        B, X, Z, H, Y = features.shape
        return self.norm(features.reshape(B * X * Z, H, Y)).view(B, X, Z, H, Y)

    def pooled(self, features: torch.Tensor) -> torch.Tensor:
        """BEV feature map ``[B, H, X', Y']`` of ``features [B, X, Z, H, Y]``: every ``bev_stride``-th
        column, normalised, z-attention pooled."""
        s = self.stride
        cols = features[:, ::s, :, :, ::s] if s > 1 else features
        bev, _ = self.pool(self.normalize(cols))  # [B, X', H, Y']
        return bev.permute(0, 2, 1, 3)

    def pool_columns(self, columns: torch.Tensor) -> torch.Tensor:
        """The same for one frame's columns ``[N, Z, H]`` (channels last, the fast Predictor path) -> ``[N, H]``."""
        if self.norm is not None:
            columns = self.norm(columns.transpose(1, 2)).transpose(1, 2)
        return self.pool.pool_channels_last(columns)

    def bev_logits(self, bev: torch.Tensor) -> torch.Tensor:
        """U-Net on the pooled BEV feature map ``[B, H, X', Y']`` -> ``[B, K or K*Z, X, Y]``
        (each output repeated over its ``s x s`` block of cells when ``bev_stride`` s > 1)."""
        return self.upsample(self.unet(bev))

    def upsample(self, low: torch.Tensor) -> torch.Tensor:
        """``[..., X', Y']`` at ``bev_stride`` -> ``[..., X, Y]``: each value repeated over its block."""
        if self.stride == 1:
            return low
        X, Y = self.bev_shape
        return low.repeat_interleave(self.stride, dim=-2).repeat_interleave(self.stride, dim=-1)[..., :X, :Y]

    def bev_classes(self, bev: torch.Tensor) -> torch.Tensor:
        """``bev_seg`` class ids ``[B, X, Y]`` uint8 of the pooled map ``[B, H, X', Y']``: the argmax
        is taken at the U-Net's resolution, then repeated (the same as upsampling the logits)."""
        logits = self.unet(bev)  # [B, K, X', Y']
        return self.upsample(logits.permute(0, 2, 3, 1).argmax(-1).to(torch.uint8))  # K last: a fast argmax

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        B, X, Z, H, Y = features.shape
        out = self.bev_logits(self.pooled(features))
        if self.task == "bev_seg":
            return out
        K = int(self.cfg.num_classes)
        column = out.view(B, K, Z, X, Y).permute(0, 1, 3, 4, 2)  # [B, K, X, Y, Z]
        voxel = _channel_matmul(self.voxel, self.normalize(features))  # [B, X, Z, K, Y]
        return column + voxel.permute(0, 3, 1, 4, 2)


class RollsDownstreamNet(RollsNet):
    """:class:`RollsNet` plus downstream heads (``heads``: task -> :class:`DownstreamConfig`).

    The backbone's parameter names are those of RollsNet, so a stage-1/2 checkpoint initialises
    it by name (``init_from``) and the Predictor's occupancy path runs unchanged. ``forward``
    adds ``<task>_logits`` for each head (shapes in :class:`DownstreamHead`).

    :meth:`freeze_backbone` stops gradients into everything but the heads and keeps the
    backbone's BatchNorm statistics fixed (its modules stay in eval mode under ``train()``).
    """

    def __init__(self, cfg: ModelConfig, grid: GridSpec, heads: dict[str, DownstreamConfig]):
        super().__init__(cfg, grid)
        if not heads:
            raise RollsError("RollsDownstreamNet: no head given")
        H = self.occ_head.first.out_features
        self.heads = nn.ModuleDict({t: DownstreamHead(t, c, H, grid) for t, c in heads.items()})
        self.backbone_frozen = False

    def head_configs(self) -> dict[str, DownstreamConfig]:
        return {t: h.cfg for t, h in self.heads.items()}

    def without_heads(self) -> RollsNet:
        """A plain :class:`RollsNet` (eval mode) with this model's backbone weights: the same
        occupancy, no downstream head (the benchmarks' reference)."""
        plain = RollsNet(self.cfg, self.grid).eval()
        plain.load_state_dict({k: v for k, v in self.state_dict().items() if not k.startswith("heads.")})
        return plain

    def freeze_backbone(self, frozen: bool = True) -> None:
        self.backbone_frozen = bool(frozen)
        for name, p in self.named_parameters():
            if not name.startswith("heads."):
                p.requires_grad_(not frozen)
        self.train(self.training)

    def train(self, mode: bool = True) -> "RollsDownstreamNet":
        super().train(mode)
        if self.backbone_frozen:
            for name, child in self.named_children():
                if name != "heads":
                    child.eval()
        return self

    def occupancy_features(self, planes: dict[str, torch.Tensor]) -> torch.Tensor:
        """``[B, X, Z, H, Y]`` occupancy features at every voxel centre (module docstring)."""
        return torch.relu(self.occ_head.dense_hidden(planes, self.grid.shape))

    def forward(self, points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int,
                queries: torch.Tensor | None = None) -> dict:
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.backbone_frozen):
            out = super().forward(points, batch_idx, batch_size, queries)
            features = self.occupancy_features(out["planes"])
        for task, head in self.heads.items():
            out[f"{task}_logits"] = head(features)
        return out


def build_net(cfg: ModelConfig, grid: GridSpec, heads: dict | None = None) -> RollsNet:
    """RollsNet, or :class:`RollsDownstreamNet` when ``heads`` (task -> config or mapping) is non-empty."""
    if not heads:
        return RollsNet(cfg, grid)
    from ..config import from_dict

    parsed = {}
    for task, c in heads.items():
        if task not in TASKS:
            raise RollsError(f"heads: unknown task {task!r}; known: {list(TASKS)}")
        parsed[task] = c if isinstance(c, DownstreamConfig) else from_dict(DownstreamConfig, c, f"heads.{task}")
    return RollsDownstreamNet(cfg, grid, parsed)
