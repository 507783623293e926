"""Moving detections and ego-motion scored against a truth, and the temporal input of ``rolls eval``.

* :class:`DynamicScore`: per-point precision / recall of the moving detections, points within
  :data:`NEAR_M` of the radar; truth moving = faster than :data:`FAST_MPS`; points on slower movers
  count neither way.
* :class:`BagTemporal`: a bag's radar scans (grid frame, as ``iter_paired_scans`` gives them) and
  its ``/odom`` through a :class:`rolls_core.temporal.TemporalInput` (the model's K-scan input),
  and through a second, odometry-free one (the Doppler ego-velocity, scored against the bag's
  ``/odom``, and the moving detections). The truth of a detection's motion is the simulator's
  ``/eval/radar_motion`` where the bag has it (the speed of the moving object behind each
  detection; ghosts, clutter and static returns 0); elsewhere (a recorded bag carries no
  per-point object velocity) its Doppler compensated with the recorded odometry, which calls a
  clutter return with a random Doppler moving too, so the support rule's dropping it reads as a
  miss there.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from msg_adapters import read_points

from ..geometry import invert
from ..motion import compensate_doppler, sensor_velocity
from ..temporal import TemporalInput, odometry_to_pose

FAST_MPS, NEAR_M = 1.0, 30.0  # the truth's moving objects: faster than this, within this of the radar
# the simulator's motion truth of each radar detection (rolls_core.sim.simulate.RADAR_MOTION_DTYPE)
MOTION_TOPIC = "/eval/radar_motion"


class DynamicScore:
    """Pooled per-point counts of moving detections against a truth."""

    def __init__(self):
        self.tp = self.fp = self.fn = 0

    def add(self, predicted: np.ndarray, truth_speed: np.ndarray, near: np.ndarray) -> None:
        """``predicted [N]`` bool (flagged moving), ``truth_speed [N]`` m/s (0: static, ghost or
        clutter), ``near [N]`` bool (within :data:`NEAR_M`). Points on movers at 1 m/s or less count
        neither way."""
        truth = (truth_speed > FAST_MPS) & near
        pred = predicted & near & ~((truth_speed > 0) & (truth_speed <= FAST_MPS))
        self.tp += int(np.sum(pred & truth))
        self.fp += int(np.sum(pred & ~truth))
        self.fn += int(np.sum(~pred & truth))

    def summary(self) -> dict:
        """``dynamic_precision``, ``dynamic_recall`` (NaN without a prediction / a truth point) and
        the counts ``dynamic_tp``, ``dynamic_fp``, ``dynamic_fn``."""
        nan = float("nan")
        return {"dynamic_precision": self.tp / (self.tp + self.fp) if self.tp + self.fp else nan,
                "dynamic_recall": self.tp / (self.tp + self.fn) if self.tp + self.fn else nan,
                "dynamic_tp": self.tp, "dynamic_fp": self.fp, "dynamic_fn": self.fn}


class BagTemporal:
    """The temporal input of one bag in ``rolls eval``.

    Args:
        bag: the bag (its ``odom_topic`` is read when present).
        grid: the model grid.
        t_grid_radar: 4x4 radar pose in the grid frame (``iter_paired_scans``'s report); also taken
            as the mount in odometry's child frame (exact for a ground-aligned grid).
        k: scans per model input.
        with_age: the K-scan input carries the age column (s) last (models with the age feature).
        planar: Doppler fit in the radar's xy plane (TI-like radars).
        elevation_sigma_deg: the sensor preset's elevation noise (the moving test's, see
            :class:`~rolls_core.temporal.TemporalInput`).
    """

    def __init__(self, bag: Path, grid, t_grid_radar: np.ndarray, k: int, planar: bool = False,
                 odom_topic: str = "/odom", with_age: bool = False, elevation_sigma_deg: float = 0.0):
        from ..data.bags import topic_messages

        self.t = np.asarray(t_grid_radar, np.float64)
        self.t_inv = invert(self.t)
        self.k, self.planar = int(k), planar
        self.model_input = TemporalInput(grid, self.t, k=self.k, planar=planar, with_age=with_age)
        self.doppler = TemporalInput(grid, self.t, k=1, planar=planar,  # odometry withheld
                                     elevation_sigma_deg=elevation_sigma_deg)
        odom = topic_messages(bag, odom_topic)  # none when the bag has no such topic
        self.odom = sorted((odometry_to_pose(m) for _, m in odom), key=lambda s: s[0])
        # the simulator's per-detection motion truth, row for row with the radar scan of its stamp
        self.motion = {stamp: read_points(m)["speed"].astype(np.float64)
                       for stamp, m in topic_messages(bag, MOTION_TOPIC)}
        self.truth_scans = {"objects": 0, "odometry": 0}
        self._fed = 0
        self.errors: list[float] = []
        self.score = DynamicScore()

    def step(self, radar_grid: np.ndarray, stamp_ns: int, scored: bool) -> np.ndarray:
        """One scan ``radar_grid [P, 5]`` (grid frame) -> the model's input, grid frame (the scan
        itself when ``k`` = 1). ``scored``: add its ego-velocity error and moving detections."""
        while self._fed < len(self.odom) and self.odom[self._fed][0] <= stamp_ns:  # /odom up to the scan, as played
            self.model_input.odom.add(*self.odom[self._fed])
            self._fed += 1
        pts = radar_grid.copy()
        pts[:, :3] = radar_grid[:, :3] @ self.t_inv[:3, :3].T.astype(np.float32) + self.t_inv[:3, 3].astype(np.float32)
        out = self.model_input.process(pts, stamp_ns) if self.k > 1 else None
        # the Doppler-only estimate runs on every scan, as in the node: each fit is the next one's prior
        est = self.doppler.process(pts, stamp_ns)
        if scored:
            self._score(pts, stamp_ns, est)
        if out is None:
            return radar_grid
        acc = out.points.copy()
        acc[:, :3] = out.points[:, :3] @ self.t[:3, :3].T.astype(np.float32) + self.t[:3, 3].astype(np.float32)
        return acc

    def _score(self, pts: np.ndarray, stamp_ns: int, est) -> None:
        twist = self.model_input.odom.twist_at(stamp_ns) if self.model_input.odom.pose_at(stamp_ns)[0] is not None \
            else None
        truth_v = sensor_velocity(self.t, twist[:3], twist[3:]) if twist is not None else None
        if truth_v is not None and est.status["ego_velocity"] is not None:
            diff = np.asarray(est.status["ego_velocity"]) - truth_v
            self.errors.append(float(np.linalg.norm(diff[:2] if self.planar else diff)))
        speed = self.motion.get(stamp_ns)
        if speed is not None and len(speed) == len(pts):  # the objects' own speeds (simulated bags)
            self.truth_scans["objects"] += 1
        elif truth_v is not None:  # the Doppler compensated with the recorded odometry
            speed = np.abs(compensate_doppler(pts[:, :3], pts[:, 4], truth_v, self.planar))
            self.truth_scans["odometry"] += 1
        else:  # neither: nothing to compare with
            return
        self.score.add(est.moving, speed, np.linalg.norm(pts[:, :3], axis=1) <= NEAR_M)

    def summary(self) -> dict:
        """``scans``, ``dynamic_precision``, ``dynamic_recall``, ``dynamic_tp`` / ``_fp`` / ``_fn``,
        ``ego_velocity_error_median`` (m/s; NaN without odometry), ``ego_scans_compared``,
        ``dynamic_truth``: scans scored per truth (``objects``: the simulator's
        ``/eval/radar_motion``; ``odometry``: the Doppler compensated with ``/odom``)."""
        return {"scans": self.k, **self.score.summary(),
                "ego_velocity_error_median": float(np.median(self.errors)) if self.errors else float("nan"),
                "ego_scans_compared": len(self.errors), "dynamic_truth": dict(self.truth_scans)}
