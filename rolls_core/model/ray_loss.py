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
from ..labels.rays import RAY_FREE, RAY_OCC

STRATA = ("occupied", "near_free", "far_free")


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
        if self.samples < 1:
            raise RollsError(f"loss.rays.samples must be >= 1, got {self.samples}")
        try:
            lo, hi = (float(v) for v in self.band)
        except (TypeError, ValueError):
            raise RollsError(f"loss.rays.band must be [low, high] in metres, got {self.band!r}") from None
        if not lo < hi:
            raise RollsError(f"loss.rays.band must have low < high, got {list(self.band)}")
        if not self.band_weight > 0 or self.band_weight == float("inf"):
            raise RollsError(f"loss.rays.band_weight must be a positive number, got {self.band_weight!r}")
        a, b = self.occupied_share, self.near_free_share
        if not (0.0 <= a <= 1.0 and 0.0 <= b <= 1.0 and a + b <= 1.0 + 1e-9):
            raise RollsError(f"loss.rays: occupied_share {a} and near_free_share {b} must be in [0, 1] "
                             "and sum to <= 1")

    def shares(self) -> tuple[float, float, float]:
        """``(q_occupied, q_near_free, q_far_free)``, summing to 1."""
        return self.occupied_share, self.near_free_share, max(1.0 - self.occupied_share - self.near_free_share, 0.0)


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
    n_vox = masks.sum(-1)  # [B, 3]
    n_obs = n_vox.sum(-1, keepdim=True)  # [B, 1]
    q = torch.tensor(cfg.shares(), dtype=torch.float64, device=dev).expand(B, 3) * (n_vox > 0)
    q = torch.where(q.sum(-1, keepdim=True) > 0, q, (n_vox > 0).double())  # every non-empty share was 0
    q = q / q.sum(-1, keepdim=True).clamp(min=1e-12)
    # integer counts per frame and stratum summing to S: floors, the remainder to the largest share
    n = torch.floor(q * S).long()
    n[torch.arange(B, device=dev), q.argmax(-1)] += S - n.sum(-1)
    # sample j of a frame belongs to stratum k when cum[k-1] <= j < cum[k]
    j = torch.arange(S, device=dev).expand(B, S)
    cum = n.cumsum(-1)  # [B, 3]
    stratum = (j[:, :, None] >= cum[:, None, :]).sum(-1).clamp(max=2)  # [B, S]
    # the r-th voxel (uniform r) of a sample's stratum, found by a search in that stratum's running count
    count = torch.gather(n_vox, 1, stratum)  # [B, S] voxels in each sample's stratum
    r = torch.floor(torch.rand(B, S, generator=generator, device=dev, dtype=torch.float64) * count).long()
    running = masks.cumsum(-1, dtype=torch.int32)  # [B, 3, V]
    flat = torch.zeros(B, S, dtype=torch.long, device=dev)
    for k in range(3):
        at = torch.searchsorted(running[:, k].contiguous(), (r + 1).int())
        flat = torch.where(stratum == k, at, flat)
    V = strata.shape[1]
    flat = flat.clamp(max=V - 1)  # an empty frame's search runs off the end: weight 0 anyway
    X, Y, Z = ray_labels.shape[1:]
    ijk = torch.stack([flat // (Y * Z), (flat // Z) % Y, flat % Z], -1).double()
    lo = torch.as_tensor(lower, dtype=torch.float64, device=dev)
    vs = torch.as_tensor(voxel, dtype=torch.float64, device=dev)
    u = torch.rand(B, S, 3, generator=generator, device=dev, dtype=torch.float64)
    points = (lo + (ijk + u) * vs).float()
    labels = (stratum == 0).float()
    pi = n_vox.double() / n_obs.clamp(min=1)  # natural shares [B, 3]
    w = (pi / (n.double() / S).clamp(min=1e-12)) * (n > 0)  # [B, 3]
    weights = torch.gather(w, 1, stratum).float()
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
