"""The ground plane under a LiDAR (robust RANSAC fit) -> the ground-aligned base frame of a bag.

Used when a bag's ``/tf_static`` has no grid frame (``base_footprint``) and the config gives no
``data.base_to_lidar``. The base frame it defines (REP 105 style): z along the plane's upward normal
with z = 0 on the plane, origin directly below the LiDAR, x along the LiDAR's x projected onto the
plane. Assumes the LiDAR is mounted roughly upright (its z axis within ``max_tilt_deg`` of the
ground normal) above mostly flat ground.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import RollsError
from ..geometry import invert, make_transform

# candidate ground points in the LiDAR frame: below the sensor, between these horizontal ranges (m)
BAND_BELOW = 0.2
MIN_RANGE, MAX_RANGE = 2.0, 40.0
MAX_POINTS = 20000  # candidates kept for scoring (a uniform subsample)
HYPOTHESES = 256  # 3-point planes drawn and scored in one batch
INLIER_DIST = 0.1  # m: a point within this distance of a plane supports it
REFINE_DIST = 0.05  # m: inliers of the least-squares refinement
MAX_TILT_DEG = 30.0
MIN_INLIER_SHARE = 0.2


@dataclass
class GroundFit:
    """A fitted ground plane, in the LiDAR frame.

    Attributes:
        normal: ``[3]`` unit upward normal of the ground (LiDAR frame).
        height: the LiDAR's height above the plane (m).
        inlier_share: share of the candidate points within ``REFINE_DIST`` of the plane.
        scans: LiDAR scans the fit used.
    """

    normal: np.ndarray
    height: float
    inlier_share: float
    scans: int

    @property
    def T_base_lidar(self) -> np.ndarray:
        """4x4 pose of the LiDAR in the fitted base frame (the LiDAR sits at ``(0, 0, height)``)."""
        n = self.normal
        x = np.array([1.0, 0.0, 0.0]) - n[0] * n  # LiDAR x projected on the plane
        x /= np.linalg.norm(x)
        t_lidar_base = make_transform(-self.height * n, np.column_stack([x, np.cross(n, x), n]))
        return invert(t_lidar_base)

    def to_dict(self) -> dict:
        """The bag report's / cache manifest's ``ground_fit`` record."""
        return {"normal": [round(float(v), 6) for v in self.normal], "height": round(float(self.height), 4),
                "inlier_share": round(float(self.inlier_share), 4), "scans": int(self.scans)}


def _inliers(points: np.ndarray, normal: np.ndarray, offset: np.ndarray, dist: float) -> np.ndarray:
    """``[H, N]`` bool: point n lies within ``dist`` of plane h (``normal [H, 3] . p + offset [H] = 0``)."""
    return np.abs(points @ normal.T + offset).T <= dist


def fit_ground(points: np.ndarray, scans: int = 1, seed: int = 0, where: str = "LiDAR ground fit") -> GroundFit:
    """Fit the ground plane to LiDAR points ``[N, >=3]`` (LiDAR frame, m; one or several scans).

    RANSAC: ``HYPOTHESES`` planes through 3 random candidate points, in one batch; planes tilted
    more than ``MAX_TILT_DEG`` from the LiDAR's z are rejected (walls); the plane with the most
    points within ``INLIER_DIST`` wins and is refined by least squares (SVD) on its points within
    ``REFINE_DIST``. Raises :class:`RollsError` naming ``where`` when no plane carries at least
    ``MIN_INLIER_SHARE`` of the candidates.
    """
    p = np.asarray(points, dtype=np.float64)[:, :3]
    p = p[np.isfinite(p).all(axis=1)]
    rho = np.hypot(p[:, 0], p[:, 1])
    p = p[(p[:, 2] < -BAND_BELOW) & (rho >= MIN_RANGE) & (rho <= MAX_RANGE)]
    if len(p) < 50:
        raise RollsError(f"{where}: only {len(p)} LiDAR points below the sensor within "
                         f"{MIN_RANGE:g}-{MAX_RANGE:g} m; set data.base_to_lidar [x, y, z, roll, pitch, yaw]")
    rng = np.random.default_rng(seed)
    if len(p) > MAX_POINTS:
        p = p[rng.choice(len(p), MAX_POINTS, replace=False)]
    tri = p[rng.integers(0, len(p), (HYPOTHESES, 3))]  # [H, 3 points, 3]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normal, axis=1)
    ok = norm > 1e-9
    normal = normal[ok] / norm[ok, None]
    normal *= np.sign(normal[:, 2:3]) + (normal[:, 2:3] == 0)  # upward
    upright = normal[:, 2] >= np.cos(np.deg2rad(MAX_TILT_DEG))
    normal, first = normal[upright], tri[ok][upright, 0]
    if len(normal) == 0:
        raise RollsError(f"{where}: no near-horizontal plane among the LiDAR points; "
                         "set data.base_to_lidar [x, y, z, roll, pitch, yaw]")
    offset = -np.einsum("ij,ij->i", normal, first)
    best = int(np.argmax(_inliers(p, normal, offset, INLIER_DIST).sum(axis=1)))
    inl = _inliers(p, normal[best:best + 1], offset[best:best + 1], INLIER_DIST)[0]
    for _ in range(2):  # least squares on the inliers, then again on the points near that plane
        centre = p[inl].mean(axis=0)
        n = np.linalg.svd(p[inl] - centre, full_matrices=False)[2][2]
        n = n if n[2] > 0 else -n
        inl = np.abs((p - centre) @ n) <= REFINE_DIST
    share = float(inl.mean())
    if share < MIN_INLIER_SHARE:
        raise RollsError(f"{where}: the best plane holds only {share:.0%} of the LiDAR points below the "
                         "sensor; set data.base_to_lidar [x, y, z, roll, pitch, yaw]")
    return GroundFit(n, -float(n @ centre), share, scans)  # the LiDAR (origin) lies above the plane
