"""Multi-scan training input: a cached frame's radar with its K-1 predecessors of the same bag,
motion-compensated into it (:func:`rolls_core.motion.accumulate`), each point carrying its age.

The cache holds radar points in the grid frame and, per frame, ``odom_pose`` = ``T_odom_grid``
at the radar stamp (:mod:`.shards`). Frame j's points land in frame i's grid frame through
``T_i_j = T_odom_grid(i)^-1 T_odom_grid(j)`` (:func:`grid_motion`). Without odometry (none in
the bag, or ``odom_dropout``) the current scan's Doppler ego-velocity gives a constant-velocity
motion instead, as the node does (``docs/readme/temporal.md``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import RollsError
from ..geometry import invert
from ..motion import (accumulate, base_twist, compensate_doppler, constant_velocity_motion, doppler_ego_velocity,
                      moving_mask, relative_transform, sensor_velocity)

TEMPORAL_K_MAX = 5  # the largest K a model is trained for (the node's ring buffer holds as many)
MIN_CACHE_VERSION = 3  # caches from then on store odom_pose / odom_twist


@dataclass
class TemporalConfig:
    """How many radar scans make one training input (``data.temporal``).

    Attributes:
        k_max: each training item draws K uniformly in 1..k_max and takes the frame's K-1
            predecessors (fewer at a bag's start); 1 is the single-scan input, unchanged.
        val_k: K of every validation item (default ``k_max``).
        odom_dropout: probability that a training item is built as if the bag had no odometry
            (older scans moved by the Doppler ego-velocity, constant-velocity model).
        max_age_s: oldest predecessor kept, s before the current scan.
        moving_threshold: ego-compensated radial speed (m/s) above which an older scan's point is
            moving and left out (:func:`rolls_core.motion.moving_mask`).
    """

    k_max: int = 1
    val_k: int | None = None
    odom_dropout: float = 0.0
    max_age_s: float = 0.5
    moving_threshold: float = 0.5

    def validate(self) -> None:
        if not 1 <= self.k_max <= TEMPORAL_K_MAX:
            raise RollsError(f"data.temporal.k_max must be in 1..{TEMPORAL_K_MAX}, got {self.k_max}")
        if self.val_k is not None and not 1 <= self.val_k <= self.k_max:
            raise RollsError(f"data.temporal.val_k must be in 1..k_max ({self.k_max}), got {self.val_k}")
        if not 0.0 <= self.odom_dropout <= 1.0:
            raise RollsError(f"data.temporal.odom_dropout must be in [0, 1], got {self.odom_dropout}")
        if not self.max_age_s > 0 or not self.moving_threshold > 0:
            raise RollsError("data.temporal.max_age_s and moving_threshold must be > 0")

    @property
    def enabled(self) -> bool:
        """Several scans (radar points get the age column)."""
        return self.k_max > 1


def check_cache(manifest: dict, where: str) -> None:
    """Refuse a cache built before frames carried their odometry (multi-scan training needs it)."""
    if int(manifest.get("version", 0)) < MIN_CACHE_VERSION:
        raise RollsError(f"{where}: cache version {manifest.get('version')} has no per-frame odometry, needed by "
                         f"data.temporal.k_max > 1; rebuild it with `rolls labels`")


def grid_motion(pose_j: np.ndarray, pose_i: np.ndarray) -> np.ndarray:
    """``T_i_j`` (4x4): frame j's grid frame -> frame i's, from their ``T_odom_grid`` poses
    (the radar points are already in the grid frame, so the mount is the identity)."""
    return relative_transform(pose_j, pose_i, np.eye(4))


def _moving(radar: np.ndarray, t_grid_radar: np.ndarray, v_radar: np.ndarray, threshold: float) -> np.ndarray:
    """``[P]`` bool moving points of grid-frame ``radar [P, 5]`` for the radar velocity ``v_radar [3]``
    (radar frame)."""
    local = (radar[:, :3].astype(np.float64) - t_grid_radar[:3, 3]) @ t_grid_radar[:3, :3]  # radar frame
    return moving_mask(compensate_doppler(local, radar[:, 4], v_radar), threshold)


def doppler_velocity(radar: np.ndarray, t_grid_radar: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
    """``[3]`` radar-frame sensor velocity fitted from grid-frame ``radar [P, 5]``'s Doppler, or None."""
    local = (radar[:, :3].astype(np.float64) - t_grid_radar[:3, 3]) @ t_grid_radar[:3, :3]
    return doppler_ego_velocity(local, radar[:, 4], rng).velocity


def stack_scans(scans: list[dict], t_grid_radar: np.ndarray | None, cfg: TemporalConfig, use_odom: bool,
                rng: np.random.Generator) -> np.ndarray:
    """One K-scan input ``[M, 6]`` float32 (x y z power doppler age, grid frame of the last scan).

    ``scans``: oldest first, the current scan last; each ``{"radar" [P, 5], "stamp" ns,
    "odom_pose" [4, 4] (NaN: none), "odom_twist" [6]}``. ``t_grid_radar``: the radar mount
    (None: unknown, then no Doppler fallback). An older scan is moved by odometry when
    ``use_odom`` and both poses are finite, else by the current scan's Doppler fit
    (:func:`rolls_core.motion.base_twist`, :func:`rolls_core.motion.constant_velocity_motion`;
    the grid frame taken as the base frame), else left out. Its moving points (Doppler
    compensated by its odometry twist, else its own Doppler fit) are left out.
    """
    now = scans[-1]
    odom_now = use_odom and np.isfinite(now["odom_pose"]).all()
    cv = None
    if not odom_now and t_grid_radar is not None and len(scans) > 1:
        v = doppler_velocity(now["radar"], t_grid_radar, rng)
        cv = None if v is None else base_twist(t_grid_radar, v)
    clouds, transforms, ages, moving = [], [], [], []
    for s in scans[:-1]:
        dt = (now["stamp"] - s["stamp"]) / 1e9
        if odom_now and np.isfinite(s["odom_pose"]).all():
            t = grid_motion(s["odom_pose"], now["odom_pose"])
        elif cv is not None:
            t = invert(constant_velocity_motion(cv[0], cv[1], dt))  # the base at scan j -> now
        else:
            continue
        mov = None
        if t_grid_radar is not None:
            tw = s["odom_twist"]
            v = (sensor_velocity(t_grid_radar, tw[:3], tw[3:]) if use_odom and np.isfinite(tw).all()
                 else doppler_velocity(s["radar"], t_grid_radar, rng))
            mov = None if v is None else _moving(s["radar"], t_grid_radar, v, cfg.moving_threshold)
        clouds.append(s["radar"])
        transforms.append(t)
        ages.append(dt)
        moving.append(mov)
    return accumulate(clouds + [now["radar"]], transforms + [np.eye(4)], ages + [0.0], moving + [None])
