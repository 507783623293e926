"""The temporal input: the last K radar scans, odometry, and the moving detections.

:class:`TemporalInput` is what the node, ``rolls replay`` and ``rolls eval`` call once per decoded
radar cloud, before the Predictor (no rclpy here: the node owns the subscription and publishers)::

    temporal = TemporalInput(predictor.grid, t_base_radar, t_grid_radar, k=5)
    on /odom:          temporal.add_odometry(msg)                    # nav_msgs/Odometry
    on a radar cloud:  out = temporal.process(points_radar, stamp_ns)
                       points_grid = predictor.to_grid(out.points)   # [N, 5] as today
                       messages = temporal.build_messages(out, header, classes)

``k=1`` gives the decoded points unchanged (the same array: today's single-scan input). ``k>1``
gives the last ``k`` scans within ``max_age_s`` in the current radar frame: by odometry when
``/odom`` covers the scans' stamps (mode ``odom``), else by a constant-velocity motion from the
current scan's Doppler ego-velocity (mode ``doppler``), else the current scan alone (mode
``single``); ``status["fallback"]`` says why a better mode was not used. Moving points of the
older scans are left out (:func:`rolls_core.motion.accumulate`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .geometry import invert
from .grid import GridSpec
from .motion import (EgoVelocity, OdometryBuffer, ScanBuffer, ScanEntry, accumulate, base_twist, compensate_doppler,
                     constant_velocity_motion, doppler_ego_velocity, dynamic_grid, moving_mask, odometry_to_pose,
                     relative_transform, sensor_velocity, static_residual, supported)

DYNAMIC_TOPIC = "/rolls/dynamic"
DYNAMIC_GRID_TOPIC = DYNAMIC_TOPIC + "/grid"
DYNAMIC_TYPES = {DYNAMIC_TOPIC: "sensor_msgs/msg/PointCloud2", DYNAMIC_GRID_TOPIC: "nav_msgs/msg/OccupancyGrid"}
# /rolls/dynamic's point layout: grid frame (m), ego-compensated radial velocity (m/s), power (model dB)
DYNAMIC_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("v_r_comp", "<f4"), ("power", "<f4")])
# free Doppler fits in a row (about 0.75 s at 13 Hz) that contradict the recent motion before they replace it
_CONTRADICTIONS = 10
# the oldest recent motion (ns) that serves as the next Doppler fit's prior and the filter's state
_PRIOR_MAX_NS = 500_000_000
# the Doppler filter (TemporalInput._smooth): acceleration sigma (m/s^2) and the least fit sigma (m/s)
_ACCEL, _FIT_SIGMA = 2.0, 0.1
# free fits in a row agreeing with the recent motion before a scan without consensus may hold it
_CONFIRMED = 3
# fallback note of a scan whose Doppler showed nothing static near the recent motion: that motion was kept
HELD = "doppler: no static consensus near the recent motion, held it"
# scans in the buffer beyond the K used: late scans still find their neighbours
_BUFFER_SLACK = 2


def recorded_scans(ckpt: Any) -> int:
    """The K a checkpoint was trained or tuned for: ``temporal_k`` of its ``inference`` record,
    else of its ``training`` record, else 1 (a single-scan model)."""
    for record in (getattr(ckpt, "inference", None) or {}, getattr(ckpt, "training", None) or {}):
        k = record.get("temporal_k")
        if k is not None:
            return int(k)
    return 1


@dataclass
class TemporalOutput:
    """One scan's temporal result.

    Attributes:
        points: model input, radar frame of the current scan: ``[N, 5]`` x y z power doppler
            (``with_age``: ``[N, 6]``, the age in s last; no checkpoint takes it yet).
        dynamic: ``[M]`` :data:`DYNAMIC_DTYPE` moving detections of the current scan (grid frame).
        grid: ``[X, Y]`` int8 dynamic BEV grid (100 moving, 0 static in view, -1 unknown).
        v_comp: ``[P]`` float32 ego-compensated radial velocity of the current scan's points
            (m/s; 0 without an ego velocity).
        moving: ``[P]`` bool, the current scan's points taken as moving.
        status: ``mode`` (odom | doppler | single), ``k`` (scans used), ``ego_velocity`` ([3]
            radar frame m/s or None), ``ego_source`` (odom | doppler | none), ``fallback`` (why
            odometry or Doppler was not used, "" when all was well), ``moving_points``.
    """

    points: np.ndarray
    dynamic: np.ndarray | None
    grid: np.ndarray | None
    v_comp: np.ndarray | None
    moving: np.ndarray | None
    status: dict
    _pending: Any = None  # process(..., defer_moving=True): what complete() still has to compute

    def complete(self) -> "TemporalOutput":
        """Compute what ``process(..., defer_moving=True)`` left for later (the current scan's
        moving points, ``dynamic``, ``grid``, ``v_comp``, ``status["moving_points"]``); a no-op
        otherwise. Returns itself."""
        if self._pending is not None:
            pending, self._pending = self._pending, None
            pending(self)
        return self


class TemporalInput:
    """Scan buffer, odometry buffer and Doppler ego-motion for one radar.

    Args:
        grid: the model's GridSpec (the dynamic grid's geometry).
        t_base_radar: 4x4 radar mount in the base frame (odometry's child frame).
        t_grid_radar: 4x4 radar pose in the grid frame (default ``t_base_radar``: a ground-aligned grid).
        k: scans per model input (1 = the current scan only).
        max_age_s: oldest scan used, s before the current one.
        with_age: add the age column to ``points`` (a 6th column).
        planar: Doppler fit in the radar's xy plane (radars with a coarse elevation, e.g. TI).
        moving_threshold: |v_r_comp| above which a point is moving (m/s).
        min_support: other agreeing moving points within 2 m a moving point needs
            (:func:`rolls_core.motion.supported`; 0 = off).
        doppler_sigma: the radar's Doppler noise (m/s); the moving bar is at least 3 sigma.
        elevation_sigma_deg: the radar's elevation noise (degrees, its sensor preset's): a point is
            moving only when no elevation within 2 sigma of its measured one makes it static
            (:func:`rolls_core.motion.static_residual`; 0 = the measured elevation only).
        odom_max_gap_s, odom_max_extrapolation_s: see :class:`rolls_core.motion.OdometryBuffer`.
        visible: ``[X, Y]`` bool field of view for the dynamic grid (the Predictor's ``visible``).
        seed: RANSAC's random stream.
    """

    def __init__(self, grid: GridSpec, t_base_radar: np.ndarray, t_grid_radar: np.ndarray | None = None, k: int = 1,
                 max_age_s: float = 0.5, with_age: bool = False, planar: bool = False, moving_threshold: float = 0.5,
                 doppler_sigma: float = 0.1, min_support: int = 1, odom_max_gap_s: float = 0.2, odom_max_extrapolation_s: float = 0.05,
                 visible: np.ndarray | None = None, seed: int = 0, elevation_sigma_deg: float = 0.0):
        self.grid = grid
        self.k = int(k)
        self.with_age = with_age
        self.planar = planar
        self.moving_threshold = moving_threshold
        self.doppler_sigma = doppler_sigma
        self.elevation_sigma_deg = float(elevation_sigma_deg)
        self.min_support = min_support
        self.scans = ScanBuffer(self.k + _BUFFER_SLACK, max_age_s)
        self.odom = OdometryBuffer(max(2.0, 2 * max_age_s), odom_max_gap_s, odom_max_extrapolation_s)
        self.rng = np.random.default_rng(seed)
        self.set_mount(t_base_radar, t_grid_radar, visible)
        self._last: tuple[int, np.ndarray] | None = None  # (stamp, sensor velocity): the next fit's prior
        self._disagree = 0  # scans in a row whose free fit contradicted the prior
        self._held = False  # the last scan kept the prior (no static consensus near it)
        self._switched = False  # this scan's free fit replaced the prior (the filter restarts)
        self._filter: tuple[int, np.ndarray, np.ndarray] | None = None  # (stamp, velocity, variance) of _smooth
        self._agree = 0  # free fits in a row that agreed with their prior (the motion is confirmed at _CONFIRMED)
        self._pending: TemporalOutput | None = None  # a defer_moving output not completed yet

    def set_mount(self, t_base_radar: np.ndarray, t_grid_radar: np.ndarray | None = None,
                  visible: np.ndarray | None = None) -> None:
        """A new radar mount (the node's radar_to_grid changed)."""
        self.t_base_radar = np.asarray(t_base_radar, np.float64)
        self.t_grid_radar = self.t_base_radar if t_grid_radar is None else np.asarray(t_grid_radar, np.float64)
        self.visible = visible

    def add_odometry(self, msg: Any) -> None:
        """One nav_msgs/Odometry (any arrival order)."""
        stamp, pose, twist = odometry_to_pose(msg)
        self.odom.add(stamp, pose, twist)

    def _ego(self, pts: np.ndarray, stamp: int, pose_now: np.ndarray | None) -> tuple[Any, np.ndarray | None, str]:
        """(Doppler fit, sensor velocity [3] or None, its source)."""
        self._held = self._switched = False
        fit = doppler_ego_velocity(pts[:, :3], pts[:, 4], self.rng, planar=self.planar)
        if self._last is not None and 0 < stamp - self._last[0] <= _PRIOR_MAX_NS:
            prior, tol = self._last[1], 1.0 + 10.0 * (stamp - self._last[0]) / 1e9  # 10 m/s^2 of change at most
            if fit.velocity is not None and np.linalg.norm(fit.velocity - prior) <= tol:
                self._disagree = 0
                self._agree += 1
            else:  # a close vehicle can outvote the scene: trust the recent motion, unless contradicted 10 times
                self._disagree += 1
                # near the prior a small consensus is credible: the static scene behind a passing truck
                near = None if self._disagree >= _CONTRADICTIONS else doppler_ego_velocity(
                    pts[:, :3], pts[:, 4], self.rng, planar=self.planar, prior=prior, prior_tolerance=tol,
                    min_inlier_ratio=0.05)
                if near is None:
                    self._disagree = self._agree = 0  # the free fit has held long enough: the motion did change
                    self._switched = True
                elif near.velocity is not None:
                    fit = near
                elif self._agree >= _CONFIRMED:  # nothing static near a confirmed motion in view (a truck
                    # filling the field of view): hold it; an unconfirmed one (the first scans) gives way
                    fit = EgoVelocity(np.array(prior, np.float64), np.zeros(len(pts), bool), planar=self.planar)
                    self._held = True
                else:  # the free fit replaces an unconfirmed motion
                    self._agree = 0
                    self._switched = True
        twist = self.odom.twist_at(stamp) if pose_now is not None else None
        if twist is not None:
            return fit, sensor_velocity(self.t_base_radar, twist[:3], twist[3:]), "odom"
        if fit.velocity is not None:
            return fit, self._smooth(fit, stamp), "doppler"
        self._filter = None
        return fit, None, "none"

    def _smooth(self, fit: Any, stamp: int) -> np.ndarray:
        """The Doppler fit through a constant-velocity filter (per axis): the prediction's variance
        grows by (``_ACCEL`` x dt)^2 a scan, the fit weighs by its own sigma (at least
        ``_FIT_SIGMA``), so a dense scan's precise fit passes almost unchanged and a sparse scan's
        noisy one is averaged with the recent motion. A held scan keeps the prediction; a change
        of motion accepted over the prior (or a gap over 0.5 s) restarts the filter at the fit."""
        r = np.maximum(np.nan_to_num(np.asarray(fit.sigma, np.float64), nan=1.0), _FIT_SIGMA) ** 2
        st = self._filter
        if st is None or self._switched or not 0 < stamp - st[0] <= _PRIOR_MAX_NS:
            v, var = np.asarray(fit.velocity, np.float64).copy(), r
        else:
            var_pred = st[2] + (_ACCEL * (stamp - st[0]) / 1e9) ** 2
            if self._held:
                v, var = st[1], var_pred
            else:
                gain = var_pred / (var_pred + r)
                v, var = st[1] + gain * (np.asarray(fit.velocity, np.float64) - st[1]), (1.0 - gain) * var_pred
        if self.planar:
            v = np.array([v[0], v[1], 0.0])
        self._filter = (stamp, v, var)
        return v

    def process(self, points: np.ndarray, stamp_ns: int, defer_moving: bool = False) -> TemporalOutput:
        """One decoded radar cloud ``points [P, 5]`` float32 (radar frame, model scale) at
        ``stamp_ns`` -> :class:`TemporalOutput`.

        ``defer_moving``: return as soon as the model input (``points``) and the ego motion are
        known, and leave the current scan's moving points, ``dynamic`` and ``grid`` to
        :meth:`TemporalOutput.complete` (the node publishes the occupancy grid in between). The
        next ``process`` call completes a pending output first, so the scan buffer never holds a
        scan without its moving points."""
        if self._pending is not None:
            self._pending.complete()
        pts = np.asarray(points)
        stamp = int(stamp_ns)
        pose_now, odom_reason = self.odom.pose_at(stamp)
        fit, v_s, source = self._ego(pts, stamp, pose_now)
        self._last = (stamp, v_s) if v_s is not None else None
        entry = ScanEntry(stamp, pts, pose_now, None, fit)
        self.scans.insert(entry)
        fallback = [odom_reason] if odom_reason else []
        if self._held and source == "doppler":
            fallback.append(HELD)
        if v_s is None:
            fallback.append(f"doppler: {fit.reason}")
        used, transforms, ages, how = [], [], [], set()
        if self.k > 1:
            cv = base_twist(self.t_base_radar, fit.velocity) if fit.velocity is not None else None
            for e in self.scans.window(stamp, self.k)[:-1]:
                dt = (stamp - e.stamp_ns) / 1e9
                pose_i = e.pose if e.pose is not None else self.odom.pose_at(e.stamp_ns)[0]  # odometry may come late
                if pose_now is not None and pose_i is not None:
                    t, kind = relative_transform(pose_i, pose_now, self.t_base_radar), "odom"
                elif cv is not None:
                    delta = constant_velocity_motion(cv[0], cv[1], dt)
                    t, kind = invert(self.t_base_radar) @ invert(delta) @ self.t_base_radar, "doppler"
                else:
                    continue
                used.append(e)
                transforms.append(t)
                ages.append(dt)
                how.add(kind)
        if used:
            acc = accumulate([e.points for e in used] + [pts], transforms + [np.eye(4)], ages + [0.0],
                             [e.moving for e in used] + [None])  # the current scan keeps its moving points
            out_points = acc if self.with_age else np.ascontiguousarray(acc[:, :5])
        elif self.with_age:
            out_points = np.column_stack([pts, np.zeros(len(pts), np.float32)]).astype(np.float32)
        else:
            out_points = pts  # the single-scan input, untouched
        mode = "single" if not used else ("doppler" if "doppler" in how else "odom")
        status = {"mode": mode, "k": 1 + len(used), "ego_velocity": None if v_s is None else [float(v) for v in v_s],
                  "ego_source": source, "fallback": "; ".join(fallback) if self.k > 1 or v_s is None or self._held else "",
                  "moving_points": None}
        out = TemporalOutput(out_points, None, None, None, None, status)
        t_grid_radar, visible = self.t_grid_radar, self.visible

        def moving_part(out: TemporalOutput) -> None:  # the current scan's moving points and /rolls/dynamic
            if v_s is not None:
                v_comp = compensate_doppler(pts[:, :3], pts[:, 4], v_s, self.planar)
                residual = static_residual(pts[:, :3], pts[:, 4], v_s, self.planar, self.elevation_sigma_deg)
                moving = supported(pts, v_comp, moving_mask(residual, self.moving_threshold, self.doppler_sigma),
                                   min_neighbours=self.min_support)
            else:
                v_comp, moving = np.zeros(len(pts), np.float32), np.zeros(len(pts), bool)
            entry.moving = moving
            in_grid = pts[:, :3].astype(np.float64) @ t_grid_radar[:3, :3].T + t_grid_radar[:3, 3]
            dyn = np.empty(int(moving.sum()), DYNAMIC_DTYPE)
            for i, c in enumerate("xyz"):
                dyn[c] = in_grid[moving, i]
            dyn["v_r_comp"], dyn["power"] = v_comp[moving], pts[moving, 3]
            out.dynamic, out.grid = dyn, dynamic_grid(in_grid, moving, self.grid, visible)
            out.v_comp, out.moving = v_comp, moving
            out.status["moving_points"] = int(moving.sum())
            if self._pending is out:
                self._pending = None

        out._pending = moving_part
        if defer_moving:
            self._pending = out
            return out
        return out.complete()

    def build_messages(self, out: TemporalOutput, header: Any, classes: Any) -> dict[str, Any]:
        """``{DYNAMIC_TOPIC: PointCloud2, DYNAMIC_GRID_TOPIC: OccupancyGrid}`` of ``out``, with
        ``header`` (the grid frame and the radar cloud's stamp) and the message ``classes``
        (``msg_adapters.rclpy_classes()`` or ``rosbags_classes()``)."""
        import msg_adapters

        return {DYNAMIC_TOPIC: msg_adapters.numpy_to_pointcloud2(out.dynamic, header, classes=classes),
                DYNAMIC_GRID_TOPIC: msg_adapters.numpy_to_occupancy_grid(out.grid, self.grid, header, classes=classes)}

