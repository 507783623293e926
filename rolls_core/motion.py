"""Radar motion: Doppler ego-velocity, ego-compensated radial velocity, moving detections,
multi-scan accumulation, and the scan / odometry buffers behind them.

Conventions (the simulator's and every sensor preset's, after ``SensorPreset.decode``: Doppler on
the model's scale, m/s): a detection's Doppler is its radial velocity relative to the moving
radar, ``v_r = (v_object - v_sensor) . d``, ``d`` the unit direction radar -> point, negative =
approaching. A static point therefore has ``v_r = -d . v_sensor`` (:func:`doppler_ego_velocity`
fits ``v_sensor`` from that), and the ego-compensated radial velocity is the object's own radial
speed ``v_comp = v_r + d . v_sensor`` (:func:`compensate_doppler`).

Poses are 4x4 float64 ``T_a_b`` (:mod:`rolls_core.geometry`): odometry gives ``T_odom_base`` at a
stamp, the mount ``T_base_radar``; a point of scan i lands in the current radar frame through
``T_now_i = (T_odom_base(now) T_base_radar)^-1 T_odom_base(t_i) T_base_radar``.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from .errors import RollsError
from .geometry import invert, make_transform, quaternion_from_matrix, quaternion_to_matrix
from .grid import GridSpec

# Fallback reasons (OdometryBuffer.pose_at, TemporalInput status): why a scan had no odometry pose.
NO_ODOM, ODOM_STALE, ODOM_GAP, BEFORE_ODOM = "no_odom", "odom_stale", "odom_gap", "before_odom"
# int8 semantics of the dynamic BEV grid (nav_msgs/OccupancyGrid values)
DYN_MOVING, DYN_STATIC, DYN_UNKNOWN = 100, 0, -1


# ---- Doppler ego-velocity -----------------------------------------------------------------------
@dataclass
class EgoVelocity:
    """The radar's own velocity fitted from one scan's Doppler.

    Attributes:
        velocity: ``[3]`` float64 sensor velocity in the radar frame (m/s; ``planar``: z = 0), or
            None when no fit was possible (``reason`` says why).
        inliers: ``[N]`` bool, the points taken as static (all False without a fit).
        residual_rms: RMS of the inliers' Doppler residual (m/s).
        inlier_ratio: share of the scan's points that are inliers.
        sigma: ``[3]`` 1-sigma of ``velocity`` per axis from the inlier fit (m/s).
        planar: the velocity was fitted in the radar's xy plane (z = 0; the directions keep their elevation).
        reason: "" for a fit, else why there is none.
    """

    velocity: np.ndarray | None
    inliers: np.ndarray
    residual_rms: float = float("nan")
    inlier_ratio: float = 0.0
    sigma: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    planar: bool = False
    reason: str = ""


def directions(points: np.ndarray) -> np.ndarray:
    """``[N, 3]`` float64 unit directions radar -> point of ``points [N, >=3]`` (radar frame)."""
    p = np.asarray(points, dtype=np.float64)[:, :3]
    n = np.linalg.norm(p, axis=1, keepdims=True)
    return p / np.maximum(n, 1e-9)


def doppler_ego_velocity(points: np.ndarray, doppler: np.ndarray, rng: np.random.Generator, *,
                         planar: bool = False, threshold: float = 0.3, hypotheses: int = 128,
                         min_points: int = 6, min_inlier_ratio: float = 0.2, refits: int = 2,
                         cell_m: float = 2.0, prior: np.ndarray | None = None,
                         prior_tolerance: float = 2.0, score_points: int = 384) -> EgoVelocity:
    """Instantaneous radar ego-motion: RANSAC over ``v_r = -d . v_sensor`` of static points.

    ``points [N, >=3]`` radar frame (m), ``doppler [N]`` radial velocity (m/s, the convention of the
    module docstring). All ``hypotheses`` minimal solves (3 points; 2 when ``planar``) run at once
    as one batched solve; the hypothesis with the best truncated-square score (MSAC) gives the
    inliers (``|residual| < threshold`` m/s), then ``refits`` least-squares refits on the inliers.
    The score weighs each point by one over the points in its ``cell_m`` x ``cell_m`` cell of the
    radar's xy plane, so each cell votes once: a vehicle close by or driving ahead (many points
    in two or three cells) cannot outvote the static scene spread over the field of view (on the
    sparse TI-like preset a vehicle ahead otherwise held 15 of 40 points, the static scene 8);
    ``prior [3]`` (radar frame, e.g. the previous scan's fit or odometry) rejects hypotheses more
    than ``prior_tolerance`` m/s away from it.
    No fit (``velocity`` None, ``reason`` set) for fewer than ``min_points`` points or a best
    inlier share below ``min_inlier_ratio``.
    """
    d = directions(points)
    r = np.asarray(doppler, dtype=np.float64).reshape(-1)
    n, m = len(r), (2 if planar else 3)
    none = np.zeros(n, bool)
    if n < max(min_points, m + 1):
        return EgoVelocity(None, none, planar=planar, reason=f"too few points ({n} < {max(min_points, m + 1)})")
    a = d[:, :m]
    idx = rng.integers(0, n, size=(hypotheses, m))
    sys_a, sys_b = a[idx], -r[idx]  # [H, m, m], [H, m]
    det = np.linalg.det(sys_a)
    ok = np.abs(det) > 1e-6  # repeated or collinear picks: no unique solution
    sys_a[~ok] = np.eye(m)
    v = np.linalg.solve(sys_a, sys_b[..., None])[..., 0]  # [H, m]
    # hypotheses are scored on at most score_points points; the refits below use all of them
    sub = rng.choice(n, score_points, replace=False) if n > score_points else slice(None)
    res = r[None, sub] + v @ a[sub].T  # [H, S]
    xy = np.floor(np.asarray(points, np.float64)[sub, :2] / cell_m).astype(np.int64)
    cell = (xy[:, 0] + 2 ** 20) * 2 ** 21 + (xy[:, 1] + 2 ** 20)
    _, inverse, counts = np.unique(cell, return_inverse=True, return_counts=True)
    weight = 1.0 / counts[inverse]
    score = np.minimum(res * res, threshold * threshold) @ weight
    score[~ok] = np.inf
    if prior is not None:
        score[np.linalg.norm(v - np.asarray(prior, np.float64)[:m], axis=1) > prior_tolerance] = np.inf
    best = int(np.argmin(score))
    if not np.isfinite(score[best]):
        why = "near the prior" if prior is not None else "non-degenerate"
        return EgoVelocity(None, none, planar=planar, reason=f"no {why} hypothesis")
    vb = v[best]
    inl = np.abs(r + a @ vb) < threshold
    for _ in range(refits):
        if inl.sum() < m + 1:
            break
        vb = np.linalg.lstsq(a[inl], -r[inl], rcond=None)[0]
        inl = np.abs(r + a @ vb) < threshold
    ratio = float(inl.mean())
    if ratio < min_inlier_ratio or inl.sum() < m + 1:
        return EgoVelocity(None, none, inlier_ratio=ratio, planar=planar,
                           reason=f"no consensus (inlier share {ratio:.2f} < {min_inlier_ratio:g})")
    e = r[inl] + a[inl] @ vb
    rms = float(np.sqrt(np.mean(e * e)))
    dof = max(int(inl.sum()) - m, 1)
    cov = np.linalg.pinv(a[inl].T @ a[inl]) * float(e @ e) / dof
    vel, sig = np.zeros(3), np.zeros(3)
    vel[:m], sig[:m] = vb, np.sqrt(np.maximum(np.diag(cov), 0.0))
    return EgoVelocity(vel, inl, rms, ratio, sig, planar)


def compensate_doppler(points: np.ndarray, doppler: np.ndarray, v_sensor: np.ndarray,
                       planar: bool = False) -> np.ndarray:
    """``[N]`` float32 ego-compensated radial velocity ``v_r + d . v_sensor`` (m/s): the object's
    own radial speed, ~0 for static points. ``v_sensor [3]`` in the radar frame of ``points``
    (``planar``: its z is taken as 0)."""
    d = directions(points)
    if planar:
        v_sensor = np.array([v_sensor[0], v_sensor[1], 0.0])
    return (np.asarray(doppler, np.float64) + d @ np.asarray(v_sensor, np.float64)).astype(np.float32)


def static_residual(points: np.ndarray, doppler: np.ndarray, v_sensor: np.ndarray, planar: bool = False,
                    elevation_sigma_deg: float = 0.0, n_sigma: float = 2.0) -> np.ndarray:
    """``[N]`` float32: the smallest ``|v_r + d(el) . v_sensor|`` (m/s) over the elevations ``el``
    within ``n_sigma * elevation_sigma_deg`` of each point's measured one (the azimuth as
    measured). A radar with a coarse elevation (TI IWR6843: 10 deg) puts a static return's
    direction several degrees off, and at speed that alone moves its compensated Doppler past the
    moving bar (10 m/s x (1 - cos 20 deg) = 0.6 m/s): a point is moving only when no elevation its
    sensor could have mistaken makes it static. With ``elevation_sigma_deg`` 0 it is
    ``|compensate_doppler(...)|``."""
    if elevation_sigma_deg <= 0.0:
        return np.abs(compensate_doppler(points, doppler, v_sensor, planar))
    p = np.asarray(points, np.float64)[:, :3]
    v = np.asarray(v_sensor, np.float64)
    vz = 0.0 if planar else float(v[2])
    az = np.arctan2(p[:, 1], p[:, 0])
    el = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    proj = np.cos(az) * v[0] + np.sin(az) * v[1]
    # d(el) . v = cos(el) proj + sin(el) vz = R cos(el - phi): its extremes over [lo, hi] lie at the
    # ends, at phi (the largest) or at phi + pi (the smallest) when inside
    r, phi = np.hypot(proj, vz), np.arctan2(vz, proj)
    w = np.radians(n_sigma * elevation_sigma_deg)
    lo, hi = np.maximum(el - w, -np.pi / 2), np.minimum(el + w, np.pi / 2)
    c_lo, c_hi = np.cos(lo - phi), np.cos(hi - phi)
    inside = lambda a: np.mod(a - lo, 2 * np.pi) <= hi - lo  # noqa: E731
    c_max = np.where(inside(phi), 1.0, np.maximum(c_lo, c_hi))
    c_min = np.where(inside(phi + np.pi), -1.0, np.minimum(c_lo, c_hi))
    d = np.asarray(doppler, np.float64)
    a, b = d + r * c_min, d + r * c_max
    return np.where((a <= 0.0) & (b >= 0.0), 0.0, np.minimum(np.abs(a), np.abs(b))).astype(np.float32)


def moving_mask(v_comp: np.ndarray, threshold: float = 0.5, doppler_sigma: float = 0.0,
                n_sigma: float = 3.0) -> np.ndarray:
    """``[N]`` bool: ``|v_comp| > max(threshold, n_sigma * doppler_sigma)`` (m/s), so a noisier
    Doppler (or ego-velocity) raises the bar above its own noise."""
    return np.abs(np.asarray(v_comp)) > max(float(threshold), n_sigma * float(doppler_sigma))


def supported(points: np.ndarray, v_comp: np.ndarray, moving: np.ndarray, cell: float = 1.0,
              dv: float = 1.0, min_neighbours: int = 1) -> np.ndarray:
    """``moving [N]`` keeping only points with at least ``min_neighbours`` other moving points
    that agree: in the same or a neighbouring ``cell`` m BEV cell and the same or a neighbouring
    ``dv`` m/s bin of ``v_comp`` (so within about 2 cells and 2 bins). An object gives several
    detections that agree; a false alarm (clutter, random Doppler) stands alone."""
    idx = np.flatnonzero(moving)
    if idx.size == 0 or min_neighbours <= 0:
        return np.asarray(moving, bool).copy()
    p = np.asarray(points, np.float64)[idx]
    key = np.column_stack([np.floor(p[:, 0] / cell), np.floor(p[:, 1] / cell),
                           np.floor(np.asarray(v_comp, np.float64)[idx] / dv)]).astype(np.int64)
    base = np.int64(1 << 20)
    packed = lambda k: (k[:, 0] * base + k[:, 1]) * base + k[:, 2]  # noqa: E731 - bins span < 2^20
    keys, counts = np.unique(packed(key), return_counts=True)
    total = np.zeros(len(idx), np.int64)
    for off in np.stack(np.meshgrid(*[(-1, 0, 1)] * 3, indexing="ij"), -1).reshape(-1, 3):
        q = packed(key + off)
        at = np.minimum(np.searchsorted(keys, q), len(keys) - 1)
        total += np.where(keys[at] == q, counts[at], 0)
    out = np.zeros(len(moving), bool)
    out[idx[total - 1 >= min_neighbours]] = True
    return out


def sensor_velocity(t_base_radar: np.ndarray, v_base: np.ndarray, omega_base: np.ndarray) -> np.ndarray:
    """``[3]`` radar-frame velocity of a radar mounted at ``t_base_radar`` on a base moving with
    ``v_base [3]``, ``omega_base [3]`` (m/s, rad/s, base frame: nav_msgs/Odometry's twist)."""
    r = t_base_radar[:3, 3]
    return t_base_radar[:3, :3].T @ (np.asarray(v_base, np.float64) + np.cross(omega_base, r))


def base_twist(t_base_radar: np.ndarray, v_sensor: np.ndarray, min_lever_m: float = 0.5
               ) -> tuple[np.ndarray, float]:
    """``(v_base [3], yaw rate rad/s)`` of a ground vehicle that cannot slide sideways (base
    lateral velocity 0) from its radar's velocity ``v_sensor [3]`` (radar frame): the lever arm
    ``x`` of the mount turns the radar's lateral speed into a yaw rate, ``w = v_y / x``. A mount
    within ``min_lever_m`` of the base's x = 0 gives yaw rate 0 (not observable)."""
    r = t_base_radar[:3, 3]
    v = t_base_radar[:3, :3] @ np.asarray(v_sensor, np.float64)
    w = float(v[1] / r[0]) if abs(r[0]) >= min_lever_m else 0.0
    return v - np.cross([0.0, 0.0, w], r), w


def constant_velocity_motion(v_base: np.ndarray, yaw_rate: float, dt: float) -> np.ndarray:
    """4x4 pose of the base after ``dt`` s at constant forward/lateral velocity ``v_base [3]`` and
    ``yaw_rate`` (rad/s), in the base frame at the start (a planar arc; z velocity ignored)."""
    th = yaw_rate * dt
    vx, vy = float(v_base[0]), float(v_base[1])
    if abs(th) < 1e-9:
        dx, dy = vx * dt, vy * dt
    else:  # exact integral of a body-frame constant twist
        s, c = math.sin(th), math.cos(th)
        dx = (vx * s - vy * (1 - c)) / yaw_rate
        dy = (vx * (1 - c) + vy * s) / yaw_rate
    rot = np.array([[math.cos(th), -math.sin(th), 0.0], [math.sin(th), math.cos(th), 0.0], [0.0, 0.0, 1.0]])
    return make_transform((dx, dy, 0.0), rot)


# ---- poses over time ----------------------------------------------------------------------------
def odometry_to_pose(msg) -> tuple[int, np.ndarray, np.ndarray]:
    """A nav_msgs/Odometry (rclpy or rosbags) -> ``(stamp ns, T_odom_base 4x4, twist [6])``: the
    pose of ``child_frame_id`` in ``header.frame_id``, its linear (m/s) and angular (rad/s)
    velocity in ``child_frame_id`` (the message's own convention)."""
    st = msg.header.stamp
    stamp = int(st.sec) * 1_000_000_000 + int(getattr(st, "nanosec", getattr(st, "nsec", 0)))
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    t = make_transform((p.x, p.y, p.z), quaternion_to_matrix((q.x, q.y, q.z, q.w)))
    lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
    return stamp, t, np.array([lin.x, lin.y, lin.z, ang.x, ang.y, ang.z], np.float64)


def interpolate_pose(t_a: np.ndarray, t_b: np.ndarray, u: float) -> np.ndarray:
    """4x4 pose a fraction ``u`` from ``t_a`` to ``t_b`` (translation linear, rotation slerp;
    ``u`` outside [0, 1] extrapolates)."""
    qa, qb = np.asarray(quaternion_from_matrix(t_a[:3, :3])), np.asarray(quaternion_from_matrix(t_b[:3, :3]))
    if qa @ qb < 0:
        qb = -qb
    dot = float(np.clip(qa @ qb, -1.0, 1.0))
    ang = math.acos(dot)
    if ang < 1e-9:
        q = qa
    else:
        q = (math.sin((1 - u) * ang) * qa + math.sin(u * ang) * qb) / math.sin(ang)
    return make_transform((1 - u) * t_a[:3, 3] + u * t_b[:3, 3], quaternion_to_matrix(q))


class OdometryBuffer:
    """Odometry samples ``(stamp ns, T_odom_base 4x4)`` kept sorted by stamp, whatever order they
    arrive in (a repeated stamp replaces the older sample), for the last ``max_age_s`` s before the
    newest. :meth:`pose_at` interpolates between the two samples around a scan's stamp."""

    def __init__(self, max_age_s: float = 2.0, max_gap_s: float = 0.2, max_extrapolation_s: float = 0.05):
        self.max_age_ns = int(max_age_s * 1e9)
        self.max_gap_ns = int(max_gap_s * 1e9)
        self.max_extra_ns = int(max_extrapolation_s * 1e9)
        self.stamps: list[int] = []
        self.poses: list[np.ndarray] = []
        self.twists: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self.stamps)

    def add(self, stamp_ns: int, pose: np.ndarray, twist: np.ndarray | None = None) -> None:
        """Insert one sample (late and out-of-order ones go to their place); ``twist [6]``: linear
        (m/s) and angular (rad/s) velocity in the base frame, as nav_msgs/Odometry gives it."""
        tw = np.full(6, np.nan) if twist is None else np.asarray(twist, np.float64).reshape(6)
        i = bisect.bisect_left(self.stamps, int(stamp_ns))
        if i < len(self.stamps) and self.stamps[i] == int(stamp_ns):
            self.poses[i], self.twists[i] = np.asarray(pose, np.float64), tw
        else:
            self.stamps.insert(i, int(stamp_ns))
            self.poses.insert(i, np.asarray(pose, np.float64))
            self.twists.insert(i, tw)
        cut = bisect.bisect_left(self.stamps, self.stamps[-1] - self.max_age_ns)
        del self.stamps[:cut], self.poses[:cut], self.twists[:cut]

    def twist_at(self, stamp_ns: int) -> np.ndarray | None:
        """``[6]`` twist of the sample nearest ``stamp_ns`` (None without one, or when that sample
        carries none); call after :meth:`pose_at` gave a pose, which checks the stamp is covered."""
        if not self.stamps:
            return None
        i = bisect.bisect_left(self.stamps, int(stamp_ns))
        near = [j for j in (i - 1, i) if 0 <= j < len(self.stamps)]
        j = min(near, key=lambda k: abs(self.stamps[k] - int(stamp_ns)))
        return None if np.isnan(self.twists[j]).any() else self.twists[j]

    def pose_at(self, stamp_ns: int) -> tuple[np.ndarray | None, str]:
        """``(T_odom_base at stamp_ns, "")``, or ``(None, reason)``: :data:`NO_ODOM` (no sample),
        :data:`ODOM_STALE` (the newest sample is more than ``max_extrapolation_s`` older than the
        stamp: odometry missing or late), :data:`BEFORE_ODOM` (older than every sample kept),
        :data:`ODOM_GAP` (the samples around it are more than ``max_gap_s`` apart)."""
        s = self.stamps
        if not s:
            return None, NO_ODOM
        t = int(stamp_ns)
        if t > s[-1]:
            if t - s[-1] > self.max_extra_ns or len(s) < 2:
                return (self.poses[-1], "") if t == s[-1] else (None, ODOM_STALE)
            i = len(s) - 1  # extrapolate a little past the newest sample
        elif t < s[0]:
            return None, BEFORE_ODOM
        else:
            i = max(bisect.bisect_left(s, t), 1)
            if s[i - 1] == t or (i < len(s) and s[i] == t):
                return self.poses[i - 1 if s[i - 1] == t else i], ""
        a, b = i - 1, i
        if s[b] - s[a] > self.max_gap_ns:
            return None, ODOM_GAP
        return interpolate_pose(self.poses[a], self.poses[b], (t - s[a]) / (s[b] - s[a])), ""


@dataclass
class ScanEntry:
    """One buffered scan: ``points [N, C]`` float32 radar frame (x y z power doppler ...),
    ``moving [N]`` bool, ``pose`` T_odom_base at its stamp (None when odometry had none yet) and
    its Doppler ``ego`` fit."""

    stamp_ns: int
    points: np.ndarray
    pose: np.ndarray | None = None
    moving: np.ndarray | None = None
    ego: EgoVelocity | None = None


class ScanBuffer:
    """The last ``k_max`` scans within ``max_age_s`` of the newest, sorted by stamp. A late scan
    goes to its place; one older than ``newest - max_age_s`` is not kept; a repeated stamp
    replaces the older entry."""

    def __init__(self, k_max: int, max_age_s: float):
        if k_max < 1 or not max_age_s > 0:
            raise RollsError(f"scan buffer: k_max must be >= 1 and max_age_s > 0, got {k_max}, {max_age_s}")
        self.k_max = int(k_max)
        self.max_age_ns = int(max_age_s * 1e9)
        self.entries: list[ScanEntry] = []

    def __len__(self) -> int:
        return len(self.entries)

    def insert(self, entry: ScanEntry) -> bool:
        """Add ``entry``; False when it is too old to keep."""
        stamps = [e.stamp_ns for e in self.entries]
        if stamps and entry.stamp_ns < stamps[-1] - self.max_age_ns:
            return False
        i = bisect.bisect_left(stamps, entry.stamp_ns)
        if i < len(stamps) and stamps[i] == entry.stamp_ns:
            self.entries[i] = entry
        else:
            self.entries.insert(i, entry)
        newest = self.entries[-1].stamp_ns
        self.entries = [e for e in self.entries if e.stamp_ns >= newest - self.max_age_ns][-self.k_max:]
        return True

    def window(self, stamp_ns: int, k: int) -> list[ScanEntry]:
        """Up to ``k`` entries at or before ``stamp_ns`` within ``max_age_s`` of it, oldest first
        (the last is the scan at ``stamp_ns`` when it is buffered)."""
        sel = [e for e in self.entries if stamp_ns - self.max_age_ns <= e.stamp_ns <= stamp_ns]
        return sel[-k:]


# ---- accumulation and the dynamic grid ---------------------------------------------------------
def accumulate(scans: list[np.ndarray], transforms: list[np.ndarray], ages: list[float],
               moving: list[np.ndarray | None] | None = None) -> np.ndarray:
    """Scans brought into the current radar frame, one cloud with an age column.

    ``scans[i] [N_i, C]`` float32 (x y z, then measured columns: power, Doppler), ``transforms[i]``
    4x4 ``T_now_i`` (scan i's radar frame -> the current one: :func:`relative_transform`),
    ``ages[i]`` s before the current scan (0 for it). Moving points (``moving[i]`` True) of older
    scans (age > 0) are left out: where the object was is not an obstacle now, and its
    compensated position would smear a ghost wall along its track. Measured columns are kept as
    measured (the Doppler stays relative to that scan's own sensor velocity).
    Returns ``[M, C + 1]`` float32, the age (s) last.
    """
    parts = []
    for i, (pts, t, age) in enumerate(zip(scans, transforms, ages)):
        keep = None
        if moving is not None and moving[i] is not None and age > 0:
            keep = ~np.asarray(moving[i], bool)
        p = pts if keep is None else pts[keep]
        moved = p.astype(np.float32, copy=True)
        moved[:, :3] = (p[:, :3].astype(np.float64) @ t[:3, :3].T + t[:3, 3]).astype(np.float32)
        parts.append(np.column_stack([moved, np.full(len(p), age, np.float32)]))
    if not parts:
        return np.zeros((0, 6), np.float32)
    return np.concatenate(parts).astype(np.float32, copy=False)


def relative_transform(pose_i: np.ndarray, pose_now: np.ndarray, t_base_radar: np.ndarray) -> np.ndarray:
    """``T_now_i``: scan i's radar frame -> the current radar frame, from ``T_odom_base`` at both
    stamps and the mount ``t_base_radar`` (all 4x4)."""
    return invert(pose_now @ t_base_radar) @ pose_i @ t_base_radar


def dynamic_grid(points_grid: np.ndarray, moving: np.ndarray, grid: GridSpec,
                 visible: np.ndarray | None = None) -> np.ndarray:
    """``[X, Y]`` int8 BEV grid of moving detections (OccupancyGrid values): :data:`DYN_MOVING`
    in a cell holding a moving point, :data:`DYN_STATIC` in the rest of the radar's field of view
    ``visible [X, Y]`` bool (without one: cells holding a static point), :data:`DYN_UNKNOWN`
    elsewhere. ``points_grid [N, >=3]`` grid frame (m), ``moving [N]`` bool."""
    out = np.full(grid.bev_shape, DYN_UNKNOWN, np.int8)
    inside = grid.in_bounds(points_grid)
    cells = grid.point_to_cell(points_grid[inside]) if inside.any() else np.zeros((0, 2), np.int64)
    mov = np.asarray(moving, bool)[inside]
    if visible is not None:
        out[np.asarray(visible, bool)] = DYN_STATIC
    else:
        out[cells[~mov, 0], cells[~mov, 1]] = DYN_STATIC
    out[cells[mov, 0], cells[mov, 1]] = DYN_MOVING
    return out
