"""``ModelConfig``: every size of the 4D-ROLLS network (the grid's shape comes from GridSpec)."""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import RollsError

INPUT_KEYS = ("radar", "lidar")
FUSIONS = ("sum", "gated")


@dataclass
class ModelConfig:
    """Sizes of :class:`~rolls_core.model.RollsNet`; defaults are sized for real time on 2 CPU cores.

    Attributes:
        input_key: which points of a batch the network eats, ``"radar"`` (stage 1 / 2) or
            ``"lidar"`` (the teacher); :meth:`RollsNet.forward_batch` reads
            ``batch[f"{input_key}_points"]`` and ``batch[f"{input_key}_batch_idx"]``.
        feature_scale: divisors of the two non-geometric features (power or LiDAR intensity,
            doppler in m/s) so they enter the point MLP at order 1.
        point_channels: widths of the point-wise MLP; the last is the voxel feature width C.
        pool_groups: spatial group pooling, number of groups along the collapsed axis of each
            plane: (z for BEV, x for FV, y for SV). Each group is max-pooled separately and the
            groups are concatenated (C * G channels), then a 1x1 conv makes ``plane_channels``.
        plane_channels: width of the encoder planes F_BEV, F_FV, F_SV.
        plane_stride: plane pixels per voxel along x and y (1: planes at grid resolution,
            2: half resolution). z is always at grid resolution.
        backbone_channels: widths of the per-plane 2D encoder-decoder at strides 1, 2, 4, ...
        tpv_channels: width of the decoded planes T_BEV, T_FV, T_SV.
        occ_hidden: hidden widths of the occupancy MLP (at least one layer).
        height_bias_init: initial bias (m) of the two height heads, so their ReLU starts alive.
        age_feature: the point MLP also takes each point's age (s before the current scan, the
            6th point column; divided by ``encoder.AGE_SCALE_S``): a multi-scan model. Points
            with 5 columns then enter with age 0 (a single scan).
        fusion: how the occupancy head combines the three planes. ``sum`` (the paper's): the
            weighted sum of the sampled T_BEV, T_FV, T_SV. ``gated``: the FV and SV terms of the
            first hidden layer are scaled per BEV column and channel by ``2 sigmoid(conv(T_BEV))``
            (:class:`~rolls_core.model.heads.OccupancyHead`), so a column the BEV plane holds empty
            can switch off the FV / SV features that are constant along x and y (the streaks a sum
            paints through the grid). The gate starts at 1: a ``sum`` checkpoint given as
            ``init_from`` starts as the same network.
        evidence_reach: 0 (default: off), or the reach r (voxels) of the per-voxel radar evidence
            term (:class:`~rolls_core.model.heads.RadarEvidence`): the logit of voxel (i, j, k)
            gains ``sum_{d=-r..r} (a_d + b_d x_i) log(1 + n(i, j, k + d))``, n the input points per
            voxel and x_i the voxel's x across the grid in [0, 1], so each return's own voxel and
            the r above and below it reach the logit at grid resolution, past the planes. The
            weights start at 0: a checkpoint without the term given as ``init_from`` starts as
            the same network. Not exported to ONNX.
    """

    input_key: str = "radar"
    feature_scale: tuple[float, float] = (10.0, 5.0)
    point_channels: tuple[int, ...] = (32, 32)
    pool_groups: tuple[int, int, int] = (3, 4, 4)
    plane_channels: int = 16
    plane_stride: int = 1
    backbone_channels: tuple[int, ...] = (16, 32, 64)
    tpv_channels: int = 32
    occ_hidden: tuple[int, ...] = (32,)
    height_bias_init: float = 1.0
    age_feature: bool = False
    fusion: str = "sum"
    evidence_reach: int = 0

    def validate(self) -> None:
        if self.fusion not in FUSIONS:
            raise RollsError(f"model.fusion must be one of {FUSIONS}, got {self.fusion!r}")
        if self.input_key not in INPUT_KEYS:
            raise RollsError(f"model.input_key must be one of {INPUT_KEYS}, got {self.input_key!r}")
        for name in ("point_channels", "backbone_channels", "occ_hidden"):
            v = tuple(getattr(self, name))
            if not v or any(int(c) < 1 for c in v):
                raise RollsError(f"model.{name} must be a non-empty list of positive widths, got {v!r}")
        if len(tuple(self.pool_groups)) != 3 or any(int(g) < 1 for g in self.pool_groups):
            raise RollsError(f"model.pool_groups must be 3 positive integers, got {self.pool_groups!r}")
        if any(not (s > 0) for s in self.feature_scale):
            raise RollsError(f"model.feature_scale must be positive, got {self.feature_scale!r}")
        if not 0 <= int(self.evidence_reach) <= 8:
            raise RollsError(f"model.evidence_reach must be in 0..8 voxels, got {self.evidence_reach!r}")
        for name in ("plane_channels", "tpv_channels", "plane_stride"):
            if int(getattr(self, name)) < 1:
                raise RollsError(f"model.{name} must be >= 1, got {getattr(self, name)!r}")

    def __post_init__(self) -> None:
        # lists from YAML / checkpoints become tuples so the config is hashable and stable
        for name in ("feature_scale", "point_channels", "pool_groups", "backbone_channels", "occ_hidden"):
            setattr(self, name, tuple(getattr(self, name)))
        self.validate()
