"""Ego motion along the road and rigid transforms (world = ``odom`` frame, REP 103)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry import rpy_to_matrix
from .config import EgoConfig, Extrinsic
from .world import World


def rotate(v: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """``[N, 3]`` rows of ``v [N, 3]`` rotated by ``rot [3, 3]`` (``rot @ v_i``).

    ``(rot @ v.T).T`` goes through BLAS; ``v @ rot.T`` takes numpy's slow small-matrix path
    (about 5x slower for 10^5 rows here).
    """
    return (rot @ v.T).T


@dataclass(frozen=True)
class Rigid:
    """A rigid transform ``x_parent = rot @ x_child + trans``."""

    rot: np.ndarray
    trans: np.ndarray

    @staticmethod
    def from_extrinsic(e: Extrinsic) -> "Rigid":
        return Rigid(rpy_to_matrix(np.deg2rad(e.rpy_deg)), np.asarray(e.xyz, dtype=np.float64))

    def __matmul__(self, other: "Rigid") -> "Rigid":
        return Rigid(self.rot @ other.rot, self.rot @ other.trans + self.trans)

    def inverse(self) -> "Rigid":
        return Rigid(self.rot.T, -self.rot.T @ self.trans)

    def apply(self, p: np.ndarray) -> np.ndarray:
        """``p [N, 3]`` child -> parent."""
        return rotate(np.asarray(p, dtype=np.float64), self.rot) + self.trans


@dataclass
class EgoState:
    """Ego ``base_link`` at one time: pose in world, world-frame linear (m/s) and angular (rad/s) velocity."""

    pose: Rigid
    velocity: np.ndarray
    omega: np.ndarray
    speed: float

    def point_velocity(self, offset_world: np.ndarray) -> np.ndarray:
        """World velocity of a point rigidly attached at ``offset_world`` from base_link's origin."""
        return self.velocity + np.cross(self.omega, offset_world)


class EgoTrajectory:
    """Speed ``v(t) = mean + amp sin(2 pi t / T + phi)`` within [min_speed, max_speed], along the
    road at lateral ``world.ego_offset``; arc length ``s(t)`` is the closed-form integral of ``v``."""

    def __init__(self, world: World, cfg: EgoConfig, rng: np.random.Generator, s0: float = 0.0):
        self.world = world
        self.mean = float(rng.uniform(cfg.min_speed, cfg.max_speed))
        self.amp = float(min(self.mean - cfg.min_speed, cfg.max_speed - self.mean) * rng.uniform(0.3, 1.0))
        self.omega_t = 2 * math.pi / cfg.speed_period_s
        self.phase = float(rng.uniform(0, 2 * math.pi))
        self.s0 = s0

    def speed(self, t: float) -> float:
        return self.mean + self.amp * math.sin(self.omega_t * t + self.phase)

    def arc(self, t: float) -> float:
        return self.s0 + self.mean * t - self.amp / self.omega_t * (math.cos(self.omega_t * t + self.phase) - math.cos(self.phase))

    def _frame(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        road, ground = self.world.road, self.world.ground
        xy, _ = road.place(np.array([s]), np.array([self.world.ego_offset]))
        ahead, _ = road.place(np.array([s + 1.0]), np.array([self.world.ego_offset]))
        behind, _ = road.place(np.array([s - 1.0]), np.array([self.world.ego_offset]))
        tan = ahead[0] - behind[0]  # smoothed heading: the road is a polyline
        x, y = float(xy[0, 0]), float(xy[0, 1])
        gx, gy = ground.gradient(np.array([x]), np.array([y]))
        up = np.array([-gx[0], -gy[0], 1.0])
        up /= np.linalg.norm(up)
        fwd = np.array([tan[0], tan[1], 0.0])
        fwd -= up * (fwd @ up)
        fwd /= np.linalg.norm(fwd)
        rot = np.column_stack([fwd, np.cross(up, fwd), up])
        z = float(ground.height(np.array([x]), np.array([y]))[0])
        return np.array([x, y, z]), rot

    def state(self, t: float) -> EgoState:
        s = self.arc(t)
        v = self.speed(t)
        p, rot = self._frame(s)
        dt = 0.05
        _, r_a = self._frame(self.arc(t + dt))
        _, r_b = self._frame(self.arc(t - dt))
        dyaw = math.atan2(r_a[1, 0], r_a[0, 0]) - math.atan2(r_b[1, 0], r_b[0, 0])
        dyaw = (dyaw + math.pi) % (2 * math.pi) - math.pi
        omega = rot[:, 2] * (dyaw / (2 * dt))
        return EgoState(Rigid(rot, p), rot[:, 0] * v, omega, v)
