"""The dense ray term: BCE at voxels the LiDAR observed, sampled afresh every step, calibrated.

The batch's ``ray_labels [B, X, Y, Z]`` (:mod:`rolls_core.labels.rays`: 0 free, 1 occupied,
255 unknown) split each frame's observed voxels into three strata:

* ``occupied``: voxels holding a LiDAR return;
* ``near_free``: free voxels within one voxel (26-neighbourhood) of an occupied one;
* ``far_free``: the other free voxels.

Every step :func:`ray_voxel_samples` draws S samples per frame, a share ``q_k`` of them from
stratum k (uniformly over its voxels, with replacement; each sample a uniform point inside its
voxel, label = the voxel's), biased towards surfaces by the shares. Each sample is weighted by
``w_k = pi_k / q_k``, its stratum's natural share pi_k of the frame's observed voxels over its
share of the samples. The weighted BCE (:func:`weighted_bce`) is then an unbiased estimate of
the BCE averaged over all observed voxels alike, so its optimum is each place's true occupied
frequency: the probabilities come out calibrated, not inflated by the surface-heavy sampling.
Shares of a stratum a frame lacks go to its other strata (in proportion).

The column term (``loss.w_columns``, 0: off; :func:`column_samples`) scores what the published
grid shows: each step it draws C columns per frame from the obstacle columns (a LiDAR return in
the obstacle band) and the free ones (a band voxel crossed, none hit), importance-weighted as
above, and takes the BCE of each column's largest logit over its band voxels, whose sigmoid is
the value the grid publishes. The voxel term trains every band voxel alone, so a free column's
five voxels each a little high publish their maximum; this term trains the maximum.

``band_weight`` (default 1: off) weighs the voxels whose centre lies in ``band`` (grid z, m: on
the ground-aligned grid the height above the ground; by default the obstacle band of the
published grid) ``band_weight`` times the others, whatever their label, scaled so that each
frame's weights keep a mean of 1 over its observed voxels. A weight that does not depend on the
label leaves the optimum of each voxel at its occupied frequency (still calibrated); it moves
the network's capacity towards what stands where the robot drives, away from the ground's layer
and the air above the band.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..errors import RollsError
from ..grid import layers_overlapping
from ..labels.rays import RAY_FREE, RAY_OCC

STRATA = ("occupied", "near_free", "far_free")


def _check_sampling(key: str, samples: int, band, weight_name: str, weight: float) -> None:
    """:class:`RollsError` unless ``samples`` >= 1, ``band`` is [low, high] metres with low < high
    and ``weight`` is a positive finite number (``key``: the config section the message names)."""
    if samples < 1:
        raise RollsError(f"{key}.samples must be >= 1, got {samples}")
    try:
        lo, hi = (float(v) for v in band)
    except (TypeError, ValueError):
        raise RollsError(f"{key}.band must be [low, high] in metres, got {band!r}") from None
    if not lo < hi:
        raise RollsError(f"{key}.band must have low < high, got {list(band)}")
    if not 0.0 < weight < float("inf"):
        raise RollsError(f"{key}.{weight_name} must be a positive number, got {weight!r}")


@dataclass
class RayLossConfig:
    """Sampling of the ray term (``loss.rays``).

    Attributes:
        samples: S, samples per frame and step.
        occupied_share: q of the occupied stratum (share of the S samples).
        near_free_share: q of the free voxels next to an occupied one; far free gets the rest.
    """

    samples: int = 8192
    occupied_share: float = 0.3
    near_free_share: float = 0.3
    band_weight: float = 1.0
    band: tuple[float, float] = (0.25, 2.0)

    def validate(self) -> None:
        _check_sampling("loss.rays", self.samples, self.band, "band_weight", self.band_weight)
        a, b = self.occupied_share, self.near_free_share
        if not (0.0 <= a <= 1.0 and 0.0 <= b <= 1.0 and a + b <= 1.0 + 1e-9):
            raise RollsError(f"loss.rays: occupied_share {a} and near_free_share {b} must be in [0, 1] "
                             "and sum to <= 1")

    def shares(self) -> tuple[float, float, float]:
        """``(q_occupied, q_near_free, q_far_free)``, summing to 1."""
        return self.occupied_share, self.near_free_share, max(1.0 - self.occupied_share - self.near_free_share, 0.0)


@dataclass
class ColumnLossConfig:
    """Sampling of the column term (``loss.columns``; :func:`column_samples`).

    Attributes:
        samples: C, columns per frame and step.
        obstacle_share: share of the C draws from the obstacle columns (the rest from the free).
        obstacle_weight: the obstacle columns' weight over their importance weight (1: the
            column term's optimum is each column's true obstacle frequency; above 1 it is
            inflated, as a balanced loss would).
        band: the obstacle band (grid z, m; the height above the ground on the ground-aligned
            grid), the published grid's by default.
    """

    samples: int = 2048
    obstacle_share: float = 0.5
    obstacle_weight: float = 1.0
    band: tuple[float, float] = (0.25, 2.0)

    def validate(self) -> None:
        _check_sampling("loss.columns", self.samples, self.band, "obstacle_weight", self.obstacle_weight)
        if not 0.0 <= self.obstacle_share <= 1.0:
            raise RollsError(f"loss.columns.obstacle_share must be in [0, 1], got {self.obstacle_share}")


def band_layers(z_lower: float, voxel_z: float, Z: int, band) -> torch.Tensor:
    """``[Z]`` bool: the layers whose voxel overlaps ``band`` (grid z, m), the published grid's
    rule over a flat ground (:func:`rolls_core.grid.layers_overlapping`)."""
    lo, hi = (float(v) for v in band)
    return torch.from_numpy(layers_overlapping(z_lower, voxel_z, Z, lo, hi))


def column_truth(ray_labels: torch.Tensor, layers: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(obstacle, free)`` ``[B, X, Y]`` bool of ``ray_labels [B, X, Y, Z]`` over the band's
    ``layers [Z]``: obstacle where a band voxel holds a LiDAR return, free where a band voxel was
    crossed and none holds one (the published grid's truth, on the labels' voxels)."""
    band = ray_labels[..., layers.to(ray_labels.device)]
    obstacle = (band == RAY_OCC).any(-1)
    return obstacle, (band == RAY_FREE).any(-1) & ~obstacle


def column_samples(ray_labels: torch.Tensor, lower, voxel, cfg: ColumnLossConfig,
                   generator: torch.Generator | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step's columns of the column term, all frames at once: C columns per frame, a share
    ``obstacle_share`` from the obstacle columns of :func:`column_truth`, the rest from the free
    ones, each weighted ``pi_k / q_k`` (times ``obstacle_weight`` for an obstacle column).

    Returns ``points [B, C * L, 3]`` float32 (the centres of each column's L band voxels, column
    by column), ``labels [B, C]`` (1 obstacle, 0 free) and ``weights [B, C]`` float32 (0 in a
    frame without a decided column). The term is the weighted BCE of each column's largest band
    logit, the logit of the value the grid publishes."""
    dev = ray_labels.device
    B, X, Y, Z = ray_labels.shape
    lo = torch.as_tensor(lower, dtype=torch.float64, device=dev)
    vs = torch.as_tensor(voxel, dtype=torch.float64, device=dev)
    layers = band_layers(float(lo[2]), float(vs[2]), Z, cfg.band).to(dev)
    if not layers.any():
        raise RollsError(f"loss.columns.band {list(cfg.band)} misses the grid's z range")
    obstacle, free = column_truth(ray_labels, layers)
    masks = torch.stack([obstacle.reshape(B, -1), free.reshape(B, -1)], 1)  # [B, 2, X*Y]
    flat, stratum, weights = _stratified_draw(masks, (cfg.obstacle_share, 1.0 - cfg.obstacle_share), cfg.samples,
                                              generator)
    labels = (stratum == 0).float()
    weights = torch.where(stratum == 0, weights * float(cfg.obstacle_weight), weights).float()
    ks = torch.nonzero(layers)[:, 0].double()  # [L]
    C, L = cfg.samples, ks.numel()
    ij = torch.stack([flat // Y, flat % Y], -1).double()  # [B, C, 2]
    centre_xy = lo[:2] + (ij + 0.5) * vs[:2]  # [B, C, 2]
    z = lo[2] + (ks + 0.5) * vs[2]  # [L]
    points = torch.cat([centre_xy[:, :, None, :].expand(B, C, L, 2), z.expand(B, C, L)[..., None]], -1)
    return points.reshape(B, C * L, 3).float(), labels, weights


def column_bce(logits: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The column term from ``logits [B, C * L]`` (the band voxels of :func:`column_samples`' points):
    the weighted BCE (:func:`weighted_bce`) of each column's largest band logit."""
    B, C = labels.shape
    return weighted_bce(logits.reshape(B, C, -1).amax(-1), labels, weights)


def ray_strata(ray_labels: torch.Tensor) -> torch.Tensor:
    """``[B, X, Y, Z]`` int64 stratum of each voxel: 0 occupied, 1 near free, 2 far free, 3 unknown."""
    occ = ray_labels == RAY_OCC
    free = ray_labels == RAY_FREE
    near = occ.clone()
    for axis in (1, 2, 3):  # 3x3x3 dilation as three separable 3-wide ORs (bool ops, no float pooling)
        grown = near.clone()
        n = near.shape[axis]
        grown.narrow(axis, 1, n - 1).logical_or_(near.narrow(axis, 0, n - 1))
        grown.narrow(axis, 0, n - 1).logical_or_(near.narrow(axis, 1, n - 1))
        near = grown
    s = torch.full(ray_labels.shape, 3, dtype=torch.int64, device=ray_labels.device)
    s[free & ~near] = 2
    s[free & near] = 1
    s[occ] = 0
    return s


def _stratified_draw(masks: torch.Tensor, shares, S: int, generator: torch.Generator | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """S draws per frame from the K strata of ``masks [B, K, V]`` (bool, disjoint), a share
    ``shares[k]`` of them from stratum k, uniformly over its members with replacement; shares of
    a stratum a frame lacks go to its other strata (in proportion).

    Returns ``flat [B, S]`` (the drawn members' indices in V), ``stratum [B, S]`` and the
    importance weights ``[B, S]`` float64 ``pi_k / q_k`` (natural share of stratum k over its
    share of the draws; 0 in a frame with no member)."""
    dev = masks.device
    B, K, V = masks.shape
    n_vox = masks.sum(-1)  # [B, K]
    n_obs = n_vox.sum(-1, keepdim=True)  # [B, 1]
    q = torch.tensor(tuple(shares), dtype=torch.float64, device=dev).expand(B, K) * (n_vox > 0)
    q = torch.where(q.sum(-1, keepdim=True) > 0, q, (n_vox > 0).double())  # every non-empty share was 0
    q = q / q.sum(-1, keepdim=True).clamp(min=1e-12)
    # integer counts per frame and stratum summing to S: floors, the remainder to the largest share
    n = torch.floor(q * S).long()
    n[torch.arange(B, device=dev), q.argmax(-1)] += S - n.sum(-1)
    # draw j of a frame belongs to stratum k when cum[k-1] <= j < cum[k]
    j = torch.arange(S, device=dev).expand(B, S)
    cum = n.cumsum(-1)  # [B, K]
    stratum = (j[:, :, None] >= cum[:, None, :]).sum(-1).clamp(max=K - 1)  # [B, S]
    # the r-th member (uniform r) of a draw's stratum, found by a search in that stratum's running count
    count = torch.gather(n_vox, 1, stratum)  # [B, S] members of each draw's stratum
    r = torch.floor(torch.rand(B, S, generator=generator, device=dev, dtype=torch.float64) * count).long()
    running = masks.cumsum(-1, dtype=torch.int32)  # [B, K, V]
    flat = torch.zeros(B, S, dtype=torch.long, device=dev)
    for k in range(K):
        at = torch.searchsorted(running[:, k].contiguous(), (r + 1).int())
        flat = torch.where(stratum == k, at, flat)
    flat = flat.clamp(max=V - 1)  # an empty frame's search runs off the end: weight 0 anyway
    pi = n_vox.double() / n_obs.clamp(min=1)  # natural shares [B, K]
    w = (pi / (n.double() / S).clamp(min=1e-12)) * (n > 0)  # [B, K]
    return flat, stratum, torch.gather(w, 1, stratum)


def ray_voxel_samples(ray_labels: torch.Tensor, lower, voxel, cfg: RayLossConfig,
                      generator: torch.Generator | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step's samples of the ray term (module docstring), all frames at once.

    Args:
        ray_labels: ``[B, X, Y, Z]`` uint8 (0 free, 1 occupied, 255 unknown).
        lower, voxel: ``[3]`` the grid's lower corner and voxel edges (m, grid frame).
        cfg: sample count and stratum shares.
        generator: torch RNG (default: the global one, which the loop seeds).

    Returns:
        ``points [B, S, 3]`` float32 (grid frame, m), ``labels [B, S]`` float32 (1 occupied,
        0 free) and ``weights [B, S]`` float32 (``pi_k / q_k``; 0 in a frame without an observed
        voxel). ``mean_s(weights)`` is 1 per frame with observed voxels, and
        ``mean_s(weights * labels)`` its occupied share of the observed voxels, exactly (with
        ``band_weight`` 1; otherwise both in expectation, the band's voxels counted that many times).
    """
    dev = ray_labels.device
    B = ray_labels.shape[0]
    S = cfg.samples
    strata = ray_strata(ray_labels).reshape(B, -1)  # [B, V]
    masks = torch.stack([strata == k for k in range(3)], 1)  # [B, 3, V]
    flat, stratum, weights = _stratified_draw(masks, cfg.shares(), S, generator)
    X, Y, Z = ray_labels.shape[1:]
    ijk = torch.stack([flat // (Y * Z), (flat // Z) % Y, flat % Z], -1).double()
    lo = torch.as_tensor(lower, dtype=torch.float64, device=dev)
    vs = torch.as_tensor(voxel, dtype=torch.float64, device=dev)
    u = torch.rand(B, S, 3, generator=generator, device=dev, dtype=torch.float64)
    points = (lo + (ijk + u) * vs).float()
    labels = (stratum == 0).float()
    weights = weights.float()
    if cfg.band_weight != 1.0:
        lo_b, hi_b = (float(v) for v in cfg.band)
        zc = lo[2] + (torch.arange(Z, device=dev, dtype=torch.float64) + 0.5) * vs[2]  # voxel centres
        in_band = (zc >= lo_b) & (zc < hi_b)  # [Z]
        mult = torch.where(in_band, float(cfg.band_weight), 1.0)  # [Z]
        observed = (strata < 3).reshape(B, X * Y, Z)
        # each frame's mean multiplier over its observed voxels: the weights keep a mean of 1
        mean_mult = (observed.double() * mult).sum((1, 2)) / observed.sum((1, 2)).clamp(min=1)
        k = flat % Z  # each sample's z index
        weights = (weights.double() * mult[k] / mean_mult.clamp(min=1e-12)[:, None]).float()
    return points, labels, weights


def weighted_bce(logits: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """``mean_b mean_s w * BCE(logit, label)`` over ``[B, S]``: the importance-weighted ray term."""
    bce = F.binary_cross_entropy_with_logits(logits, labels.to(logits.dtype), reduction="none")
    return (weights.to(logits.dtype) * bce).mean()
