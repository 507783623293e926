"""Procedural worlds made of analytic primitives, with semantic labels (DESIGN.md section 4).

Frame: ``world`` (= ``odom``), metres, z up. Primitives:

* ground: a smooth height field ``z = g(x, y)`` (a plane plus a few long sinusoids), label 1;
* boxes, rotated about z by ``yaw`` (buildings, walls, fences, vehicles);
* vertical cylinders (poles, trunks, pedestrians);
* axis-aligned ellipsoids (tree canopies).

Primitives carry per-object material (LiDAR reflectivity and porosity, radar cross-section
class and penetration loss) and motion (static, following the road, or straight-line).
:meth:`World.snapshot` gives the geometry at one time as flat arrays for the ray caster.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

UNLABELED, GROUND, BUILDING, VEHICLE, PEDESTRIAN, VEGETATION, POLE = range(7)
LABEL_NAMES = ("unlabeled", "ground", "building", "vehicle", "pedestrian", "vegetation", "pole")
BOX, CYLINDER, ELLIPSOID = 0, 1, 2

# Per-class LiDAR reflectivity (905 nm, Lambertian albedo) and radar cross-section per unit
# area sigma0 (dB m^2/m^2, 77 GHz, at normal incidence): metal (vehicles, poles) strongest,
# asphalt weakest (and at grazing incidence on top of that).
LIDAR_REFLECTIVITY = np.array([0.10, 0.12, 0.25, 0.45, 0.30, 0.35, 0.30], dtype=np.float64)
RADAR_RCS_DB = np.array([-20.0, -24.0, -8.0, -3.0, -8.0, -12.0, 0.0], dtype=np.float64)

STATIC, FOLLOW_PATH, LINEAR = 0, 1, 2


@dataclass
class Ground:
    """Height field ``g(x, y) = z0 + sx x + sy y + sum_k A_k sin(kx_k x + ky_k y + phi_k)`` (m),
    with its surface material (label 1)."""

    z0: float = 0.0
    slope: tuple[float, float] = (0.0, 0.0)
    waves: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # [W, 4] (A, kx, ky, phi)
    reflectivity: float = 0.12  # LiDAR albedo (asphalt ~0.1, grass ~0.25)
    rcs_db: float = -24.0  # radar sigma0 (smooth asphalt ~ -24 dB, grass ~ -19 dB)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        z = self.z0 + self.slope[0] * x + self.slope[1] * y
        for a, kx, ky, ph in self.waves:
            z = z + a * np.sin(kx * x + ky * y + ph)
        return z

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gx = np.full(np.shape(x), self.slope[0], dtype=np.float64)
        gy = np.full(np.shape(x), self.slope[1], dtype=np.float64)
        for a, kx, ky, ph in self.waves:
            c = a * np.cos(kx * x + ky * y + ph)
            gx = gx + kx * c
            gy = gy + ky * c
        return gx, gy

    def plane(self, x, y):
        """The planar part ``z0 + sx x + sy y`` of the ground."""
        return self.z0 + self.slope[0] * x + self.slope[1] * y

    def wave_bounds(self) -> tuple[float, float]:
        """``(A, G)``: bounds on ``|g - plane|`` and on ``|grad (g - plane)|`` anywhere."""
        if not len(self.waves):
            return 0.0, 0.0
        return (float(np.sum(np.abs(self.waves[:, 0]))),
                float(np.sum(np.abs(self.waves[:, 0]) * np.hypot(self.waves[:, 1], self.waves[:, 2]))))

    def bounds_near(self, x: float, y: float, radius: float) -> tuple[float, float]:
        """``(zmin, zmax)`` of the ground within ``radius`` of ``(x, y)`` (a safe bound)."""
        centre = self.z0 + self.slope[0] * x + self.slope[1] * y
        spread = np.hypot(*self.slope) * radius + float(np.abs(self.waves[:, 0]).sum())
        return centre - spread, centre + spread


class Path:
    """A road centreline: a polyline in xy parameterized by arc length ``s`` (m)."""

    def __init__(self, points: np.ndarray, closed: bool = False):
        pts = np.asarray(points, dtype=np.float64)
        if closed:
            pts = np.vstack([pts, pts[:1]])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        self.points = pts
        self.closed = closed
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self.length = float(self.s[-1])

    def pose(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``s [N]`` -> ``xy [N, 2]``, unit tangent ``[N, 2]`` (extrapolated linearly past the ends)."""
        s = np.asarray(s, dtype=np.float64)
        if self.closed:
            s = np.mod(s, self.length)
        i = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 2)
        d = self.points[i + 1] - self.points[i]
        tan = d / np.linalg.norm(d, axis=-1, keepdims=True)
        xy = self.points[i] + tan * (s - self.s[i])[..., None]
        return xy, tan

    def place(self, s: np.ndarray, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points at arc length ``s`` and lateral ``offset`` (left positive): ``xy [N, 2]``, ``yaw [N]``."""
        xy, tan = self.pose(s)
        left = np.stack([-tan[..., 1], tan[..., 0]], axis=-1)
        return xy + left * np.asarray(offset, dtype=np.float64)[..., None], np.arctan2(tan[..., 1], tan[..., 0])


@dataclass
class Scene:
    """The world at one instant, as flat arrays (world frame).

    Global primitive index ``p`` runs over boxes, then cylinders, then ellipsoids
    (``Kb + Kc + Ke = K``): box ``p`` is ``box_*[p]``, cylinder ``p`` is ``cyl_*[p - Kb]``,
    ellipsoid ``p`` is ``ell_*[p - Kb - Kc]``. Per-primitive arrays have length ``K``.

    Attributes:
        box_center [Kb, 3], box_half [Kb, 3] half extents (m), box_yaw [Kb] (rad)
        cyl_xy [Kc, 2], cyl_z [Kc, 2] (bottom, top), cyl_r [Kc]
        ell_center [Ke, 3], ell_axes [Ke, 3] semi-axes
        label [K] uint8, reflectivity [K], lidar_pass [K] LiDAR pass-through probability,
        radar_loss_db [K] penetration loss (inf = opaque), rcs_db [K], velocity [K, 3] (m/s),
        facade [K] bool (large flat surface that makes radar multipath ghosts)
    """

    ground: Ground
    box_center: np.ndarray
    box_half: np.ndarray
    box_yaw: np.ndarray
    cyl_xy: np.ndarray
    cyl_z: np.ndarray
    cyl_r: np.ndarray
    ell_center: np.ndarray
    ell_axes: np.ndarray
    label: np.ndarray
    reflectivity: np.ndarray
    lidar_pass: np.ndarray
    radar_loss_db: np.ndarray
    rcs_db: np.ndarray
    velocity: np.ndarray
    facade: np.ndarray

    @property
    def counts(self) -> tuple[int, int, int]:
        return len(self.box_yaw), len(self.cyl_r), len(self.ell_axes)

    @property
    def num_primitives(self) -> int:
        return int(sum(self.counts))

    def corners(self) -> np.ndarray:
        """``[K, 8, 3]`` corners of a box bounding each primitive (oriented for boxes)."""
        sgn = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        c, s = np.cos(self.box_yaw), np.sin(self.box_yaw)
        local = sgn[None] * self.box_half[:, None, :]
        bx = np.stack([c[:, None] * local[..., 0] - s[:, None] * local[..., 1],
                       s[:, None] * local[..., 0] + c[:, None] * local[..., 1], local[..., 2]], axis=-1)
        bx = bx + self.box_center[:, None, :]
        cyl_c = np.column_stack([self.cyl_xy, self.cyl_z.mean(axis=1)])
        cyl_h = np.column_stack([self.cyl_r, self.cyl_r, 0.5 * (self.cyl_z[:, 1] - self.cyl_z[:, 0])])
        cy = cyl_c[:, None, :] + sgn[None] * cyl_h[:, None, :]
        el = self.ell_center[:, None, :] + sgn[None] * self.ell_axes[:, None, :]
        return np.concatenate([bx, cy, el], axis=0)

    def centers(self) -> np.ndarray:
        """``[K, 3]`` centre of each primitive's bounding box."""
        cyl_c = np.column_stack([self.cyl_xy, self.cyl_z.mean(axis=1)])
        return np.concatenate([self.box_center, cyl_c, self.ell_center], axis=0)

    def radii(self) -> np.ndarray:
        """``[K]`` bounding-sphere radius of each primitive (m)."""
        cyl_h = np.column_stack([self.cyl_r, self.cyl_r, 0.5 * (self.cyl_z[:, 1] - self.cyl_z[:, 0])])
        return np.concatenate([np.linalg.norm(self.box_half, axis=1), np.linalg.norm(cyl_h, axis=1),
                               np.linalg.norm(self.ell_axes, axis=1)])


@dataclass
class World:
    """A procedural world: ground, the ego road, and primitives with motion at ``t = 0``.

    Motion per primitive: ``STATIC``; ``FOLLOW_PATH`` (boxes only: along the road at signed
    speed ``path_speed`` from ``path_s0`` with lateral ``path_offset``); ``LINEAR`` (constant
    ``lin_velocity`` from the t = 0 position).
    """

    ground: Ground
    road: Path
    ego_offset: float
    base: Scene  # geometry at t = 0
    motion: np.ndarray  # [K] int8
    path_s0: np.ndarray  # [K]
    path_speed: np.ndarray  # [K]
    path_offset: np.ndarray  # [K]
    lin_velocity: np.ndarray  # [K, 3]
    scenario: str = ""

    def snapshot(self, t: float) -> Scene:
        """The scene at time ``t`` (s since the start of the bag)."""
        b = self.base
        nb, nc, _ = b.counts
        box_c, box_yaw = b.box_center.copy(), b.box_yaw.copy()
        cyl_xy, cyl_z = b.cyl_xy.copy(), b.cyl_z.copy()
        ell_c = b.ell_center.copy()
        vel = np.zeros_like(b.velocity)

        fp = np.flatnonzero(self.motion[:nb] == FOLLOW_PATH)
        if fp.size:
            s = self.path_s0[fp] + self.path_speed[fp] * t
            xy, yaw = self.road.place(s, self.path_offset[fp])
            _, tan = self.road.pose(s)
            sign = np.sign(self.path_speed[fp])
            box_yaw[fp] = np.where(sign < 0, yaw + np.pi, yaw)
            # wheels on the ground: 0.1 m clearance under the body box
            box_c[fp] = np.column_stack([xy, self.ground.height(xy[:, 0], xy[:, 1]) + b.box_half[fp, 2] + 0.1])
            vel[fp, :2] = tan * self.path_speed[fp, None]

        lin = np.flatnonzero(self.motion == LINEAR)
        if lin.size:
            v = self.lin_velocity[lin]
            vel[lin] = v
            for kind_lo, kind_hi in ((0, nb), (nb, nb + nc), (nb + nc, b.num_primitives)):
                sel = lin[(lin >= kind_lo) & (lin < kind_hi)]
                if not sel.size:
                    continue
                dv = self.lin_velocity[sel] * t
                li = sel - kind_lo
                if kind_lo == 0:
                    box_c[li, :2] += dv[:, :2]
                    box_c[li, 2] = self.ground.height(box_c[li, 0], box_c[li, 1]) + b.box_half[li, 2] + 0.1
                elif kind_lo == nb:
                    cyl_xy[li] += dv[:, :2]
                    h = cyl_z[li, 1] - cyl_z[li, 0]
                    cyl_z[li, 0] = self.ground.height(cyl_xy[li, 0], cyl_xy[li, 1])
                    cyl_z[li, 1] = cyl_z[li, 0] + h
                else:
                    ell_c[li] += dv
        return Scene(b.ground, box_c, b.box_half, box_yaw, cyl_xy, cyl_z, b.cyl_r, ell_c, b.ell_axes,
                     b.label, b.reflectivity, b.lidar_pass, b.radar_loss_db, b.rcs_db, vel, b.facade)


class WorldBuilder:
    """Accumulates primitives (vectorized, many at once) and builds a :class:`World`."""

    def __init__(self, ground: Ground, road: Path, ego_offset: float):
        self.ground, self.road, self.ego_offset = ground, road, ego_offset
        self._parts: dict[int, list[dict]] = {BOX: [], CYLINDER: [], ELLIPSOID: []}

    def _common(self, n, label, lidar_pass, radar_loss_db, facade, motion, path_s0, path_speed, path_offset,
                lin_velocity, rcs_db=None) -> dict:
        label = np.broadcast_to(np.asarray(label, dtype=np.uint8), (n,)).copy()
        return {
            "label": label,
            "reflectivity": LIDAR_REFLECTIVITY[label],
            "rcs_db": RADAR_RCS_DB[label] if rcs_db is None else np.broadcast_to(np.asarray(rcs_db, np.float64),
                                                                               (n,)).copy(),
            "lidar_pass": np.broadcast_to(np.asarray(lidar_pass, np.float64), (n,)).copy(),
            "radar_loss_db": np.broadcast_to(np.asarray(radar_loss_db, np.float64), (n,)).copy(),
            "facade": np.broadcast_to(np.asarray(facade, bool), (n,)).copy(),
            "motion": np.broadcast_to(np.asarray(motion, np.int8), (n,)).copy(),
            "path_s0": np.broadcast_to(np.asarray(path_s0, np.float64), (n,)).copy(),
            "path_speed": np.broadcast_to(np.asarray(path_speed, np.float64), (n,)).copy(),
            "path_offset": np.broadcast_to(np.asarray(path_offset, np.float64), (n,)).copy(),
            "lin_velocity": np.broadcast_to(np.asarray(lin_velocity, np.float64), (n, 3)).copy(),
        }

    def boxes(self, xy, half, yaw, label, *, sink=0.0, lift=0.0, lidar_pass=0.0, radar_loss_db=np.inf,
              facade=False, motion=STATIC, path_s0=0.0, path_speed=0.0, path_offset=0.0,
              lin_velocity=(0.0, 0.0, 0.0), rcs_db=None) -> None:
        """Boxes standing on the ground at ``xy [N, 2]``: bottom at ``g(xy) - sink + lift``;
        ``rcs_db`` overrides the class sigma0 (e.g. a wire fence)."""
        xy = np.atleast_2d(np.asarray(xy, np.float64))
        n = len(xy)
        if n == 0:
            return
        half = np.broadcast_to(np.asarray(half, np.float64), (n, 3)).copy()
        z = self.ground.height(xy[:, 0], xy[:, 1]) - sink + lift + half[:, 2]
        part = {"center": np.column_stack([xy, z]), "half": half,
                "yaw": np.broadcast_to(np.asarray(yaw, np.float64), (n,)).copy()}
        part.update(self._common(n, label, lidar_pass, radar_loss_db, facade, motion, path_s0, path_speed,
                                 path_offset, lin_velocity, rcs_db))
        self._parts[BOX].append(part)

    def cylinders(self, xy, height, radius, label, *, z_bottom=None, lidar_pass=0.0, radar_loss_db=np.inf,
                  motion=STATIC, lin_velocity=(0.0, 0.0, 0.0)) -> None:
        """Vertical cylinders from the ground (or ``z_bottom``) up ``height``."""
        xy = np.atleast_2d(np.asarray(xy, np.float64))
        n = len(xy)
        if n == 0:
            return
        z0 = self.ground.height(xy[:, 0], xy[:, 1]) - 0.05 if z_bottom is None else np.asarray(z_bottom)
        z0 = np.broadcast_to(z0, (n,))
        h = np.broadcast_to(np.asarray(height, np.float64), (n,))
        part = {"xy": xy, "z": np.column_stack([z0, z0 + h]),
                "r": np.broadcast_to(np.asarray(radius, np.float64), (n,)).copy()}
        part.update(self._common(n, label, lidar_pass, radar_loss_db, False, motion, 0.0, 0.0, 0.0, lin_velocity))
        self._parts[CYLINDER].append(part)

    def ellipsoids(self, center, axes, label, *, lidar_pass=0.0, radar_loss_db=np.inf) -> None:
        center = np.atleast_2d(np.asarray(center, np.float64))
        n = len(center)
        if n == 0:
            return
        part = {"center": center, "axes": np.broadcast_to(np.asarray(axes, np.float64), (n, 3)).copy()}
        part.update(self._common(n, label, lidar_pass, radar_loss_db, False, STATIC, 0.0, 0.0, 0.0, (0, 0, 0)))
        self._parts[ELLIPSOID].append(part)

    def trees(self, xy, rng: np.random.Generator, scale: float = 1.0) -> None:
        """Trees: a trunk cylinder plus an ellipsoid canopy (radar-penetrable, LiDAR-porous)."""
        xy = np.atleast_2d(np.asarray(xy, np.float64))
        n = len(xy)
        if n == 0:
            return
        trunk_h = rng.uniform(2.0, 3.5, n) * scale
        trunk_r = rng.uniform(0.12, 0.25, n) * scale
        crown_r = rng.uniform(1.5, 3.0, n) * scale
        crown_h = crown_r * rng.uniform(0.8, 1.3, n)
        ground = self.ground.height(xy[:, 0], xy[:, 1])
        self.cylinders(xy, trunk_h + 0.5 * crown_h, trunk_r, VEGETATION, radar_loss_db=np.inf)
        self.ellipsoids(np.column_stack([xy, ground + trunk_h + crown_h]),
                        np.column_stack([crown_r, crown_r * rng.uniform(0.85, 1.15, n), crown_h]),
                        VEGETATION, lidar_pass=0.3, radar_loss_db=4.0)

    def build(self, scenario: str) -> World:
        def cat(kind, key, width=None):
            parts = self._parts[kind]
            if not parts:
                shape = (0,) if width is None else (0, width)
                return np.zeros(shape)
            return np.concatenate([p[key] for p in parts], axis=0)

        common = ("label", "reflectivity", "rcs_db", "lidar_pass", "radar_loss_db", "facade", "motion",
                  "path_s0", "path_speed", "path_offset", "lin_velocity")
        per = {k: np.concatenate([cat(kd, k, 3 if k == "lin_velocity" else None) for kd in (BOX, CYLINDER, ELLIPSOID)])
               for k in common}
        k = len(per["label"])
        base = Scene(
            ground=self.ground,
            box_center=cat(BOX, "center", 3), box_half=cat(BOX, "half", 3), box_yaw=cat(BOX, "yaw"),
            cyl_xy=cat(CYLINDER, "xy", 2), cyl_z=cat(CYLINDER, "z", 2), cyl_r=cat(CYLINDER, "r"),
            ell_center=cat(ELLIPSOID, "center", 3), ell_axes=cat(ELLIPSOID, "axes", 3),
            label=per["label"].astype(np.uint8), reflectivity=per["reflectivity"].astype(np.float64),
            lidar_pass=per["lidar_pass"].astype(np.float64), radar_loss_db=per["radar_loss_db"].astype(np.float64),
            rcs_db=per["rcs_db"].astype(np.float64), velocity=np.zeros((k, 3)), facade=per["facade"].astype(bool))
        return World(self.ground, self.road, self.ego_offset, base, per["motion"].astype(np.int8),
                     per["path_s0"], per["path_speed"], per["path_offset"], per["lin_velocity"], scenario)


def moving_object_of(scene, world_xyz: np.ndarray, margin: float = 0.25) -> np.ndarray:
    """``[N]`` int64 index of the moving primitive (speed > 0.1 m/s) of the simulator's ``scene``
    (``World.snapshot``) that holds each world point (within ``margin`` m of its box or cylinder), -1 for none."""
    out = np.full(len(world_xyz), -1, np.int64)
    speed = np.linalg.norm(scene.velocity, axis=1)
    nb, nc, _ = scene.counts
    for p in np.flatnonzero(speed[:nb] > 0.1):
        c, h, yaw = scene.box_center[p], scene.box_half[p], scene.box_yaw[p]
        d = world_xyz - c
        lx = np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1]
        ly = -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]
        inside = (np.abs(lx) <= h[0] + margin) & (np.abs(ly) <= h[1] + margin) & (np.abs(d[:, 2]) <= h[2] + margin)
        out[inside & (out < 0)] = p
    for p in np.flatnonzero(speed[nb:nb + nc] > 0.1):
        q = p + nb
        rad = np.hypot(world_xyz[:, 0] - scene.cyl_xy[p, 0], world_xyz[:, 1] - scene.cyl_xy[p, 1])
        z0, z1 = scene.cyl_z[p]
        inside = (rad <= scene.cyl_r[p] + margin) & (world_xyz[:, 2] >= z0 - margin) & (world_xyz[:, 2] <= z1 + margin)
        out[inside & (out < 0)] = q
    return out
