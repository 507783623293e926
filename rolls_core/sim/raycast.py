"""Vectorized ray casting against the analytic primitives of a :class:`~rolls_core.sim.world.Scene`.

Rays come from a scanning sensor (:class:`RayGrid`): ray ``(i, j)`` has elevation
``elevation[i]`` and azimuth ``azimuth[j]`` in the sensor frame, direction
``(cos el cos az, cos el sin az, sin el)``; its flat index is ``i * A + j``.

Culling: each primitive's bounding box is moved into the sensor frame, its axis-aligned
bounds there give a conservative azimuth interval (from the four xy corners) and elevation
interval (from the nearest / farthest horizontal distance), so only the rays of that
angular window are tested against it. All (primitive, ray) pairs of all windows are built
and intersected in a few numpy passes (no per-ray or per-primitive Python loop beyond the
three primitive types). The ground height field is intersected by bracketing the first
sign change of ``z_ray(t) - g(x(t), y(t))`` and refining with regula falsi.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .world import GROUND, Ground, Scene

GROUND_ID = -1


@dataclass(frozen=True)
class RayGrid:
    """The rays of a scanning sensor (sensor frame).

    Attributes:
        elevation: ``[E]`` float64 radians, strictly ascending.
        azimuth: ``[A]`` float64 radians, uniform step, ascending.
        full_circle: azimuth covers 360 deg (indices wrap around).
    """

    elevation: np.ndarray
    azimuth: np.ndarray
    full_circle: bool

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.elevation), len(self.azimuth)

    @property
    def num_rays(self) -> int:
        return len(self.elevation) * len(self.azimuth)

    @cached_property
    def directions(self) -> np.ndarray:
        """``[E * A, 3]`` float64 unit directions in the sensor frame."""
        el, az = np.meshgrid(self.elevation, self.azimuth, indexing="ij")
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)

    @property
    def azimuth_step(self) -> float:
        return float(self.azimuth[1] - self.azimuth[0]) if len(self.azimuth) > 1 else 2 * np.pi


@dataclass
class Hits:
    """Ray hits, sorted by ray then range.

    Attributes:
        ray: ``[H]`` int64 flat ray index.
        t: ``[H]`` float64 distance from the sensor origin along the unit ray (m).
        prim: ``[H]`` int64 global primitive index, :data:`GROUND_ID` for the ground.
        d_world: ``[H, 3]`` unit ray direction in the world frame (or None).
    """

    ray: np.ndarray
    t: np.ndarray
    prim: np.ndarray
    d_world: np.ndarray | None = None


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def candidate_pairs(scene: Scene, origin: np.ndarray, rot: np.ndarray, grid: RayGrid,
                    max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """(primitive, ray) pairs whose angular windows overlap: ``prim [M]``, ``ray [M]`` int64.

    ``origin [3]`` sensor position and ``rot [3, 3]`` sensor->world rotation (world frame).
    """
    k = scene.num_primitives
    if k == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    near = np.linalg.norm(scene.centers() - origin, axis=1) - scene.radii() < max_range
    idx = np.flatnonzero(near)
    if idx.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    local = (scene.corners()[idx] - origin) @ rot  # [k, 8, 3] sensor frame (v_s = R^T v_w)
    lo, hi = local.min(axis=1), local.max(axis=1)
    rx = np.stack([lo[:, 0], lo[:, 0], hi[:, 0], hi[:, 0]], axis=1)
    ry = np.stack([lo[:, 1], hi[:, 1], lo[:, 1], hi[:, 1]], axis=1)
    inside_xy = (lo[:, 0] <= 0) & (hi[:, 0] >= 0) & (lo[:, 1] <= 0) & (hi[:, 1] >= 0)
    ac = np.arctan2(0.5 * (lo[:, 1] + hi[:, 1]), 0.5 * (lo[:, 0] + hi[:, 0]))
    rel = _wrap(np.arctan2(ry, rx) - ac[:, None])
    az_lo, az_hi = ac + rel.min(axis=1), ac + rel.max(axis=1)
    dx = np.maximum(np.maximum(lo[:, 0], -hi[:, 0]), 0.0)
    dy = np.maximum(np.maximum(lo[:, 1], -hi[:, 1]), 0.0)
    rho_min = np.hypot(dx, dy)
    rho_max = np.hypot(rx, ry).max(axis=1)
    # elevation = atan2(z, rho) grows with z and, for z > 0, shrinks with rho
    el_hi = np.where(hi[:, 2] > 0, np.arctan2(hi[:, 2], rho_min), np.arctan2(hi[:, 2], rho_max))
    el_lo = np.where(lo[:, 2] < 0, np.arctan2(lo[:, 2], rho_min), np.arctan2(lo[:, 2], rho_max))
    el_lo = np.where(inside_xy, -np.pi / 2, el_lo)
    el_hi = np.where(inside_xy, np.pi / 2, el_hi)

    eps = 1e-9
    b0 = np.searchsorted(grid.elevation, el_lo - eps, side="left")
    b1 = np.searchsorted(grid.elevation, el_hi + eps, side="right")
    n_b = np.maximum(b1 - b0, 0)
    a_count = len(grid.azimuth)
    step, az0 = grid.azimuth_step, grid.azimuth[0]
    j0 = np.ceil((az_lo - az0) / step - 1e-9).astype(np.int64)
    j1 = np.floor((az_hi - az0) / step + 1e-9).astype(np.int64)
    if grid.full_circle:
        j0 = np.where(inside_xy, 0, j0)
        n_a = np.where(inside_xy, a_count, np.minimum(j1 - j0 + 1, a_count))
    else:
        # the field of view is far from +-pi, so a window either overlaps [az_0, az_A-1] or not
        j0 = np.maximum(j0, 0)
        j1 = np.minimum(j1, a_count - 1)
        n_a = np.where(inside_xy, 0, j1 - j0 + 1)
        j0 = np.where(inside_xy, 0, j0)
        n_a = np.where(inside_xy, a_count, n_a)
    n_a = np.maximum(n_a, 0)
    count = n_b * n_a
    total = int(count.sum())
    if total == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    owner = np.repeat(np.arange(idx.size), count)
    start = np.cumsum(count) - count
    k_local = np.arange(total, dtype=np.int64) - start[owner]
    na_o = n_a[owner]
    beam = b0[owner] + k_local // na_o
    col = j0[owner] + k_local % na_o
    if grid.full_circle:
        col %= a_count
    return idx[owner].astype(np.int64), beam * a_count + col


def intersect(scene: Scene, prim: np.ndarray, origin: np.ndarray, d: np.ndarray, t_min: float) -> np.ndarray:
    """Entry distance ``[M]`` of rays from ``origin`` along unit ``d [M, 3]`` into primitives
    ``prim [M]`` (global index); ``inf`` where the ray misses or starts inside."""
    nb, nc, _ = scene.counts
    t = np.full(len(prim), np.inf)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        sel = np.flatnonzero(prim < nb)
        if sel.size:
            t[sel] = _boxes(scene, prim[sel], origin, d[sel], t_min)
        sel = np.flatnonzero((prim >= nb) & (prim < nb + nc))
        if sel.size:
            t[sel] = _cylinders(scene, prim[sel] - nb, origin, d[sel], t_min)
        sel = np.flatnonzero(prim >= nb + nc)
        if sel.size:
            t[sel] = _ellipsoids(scene, prim[sel] - nb - nc, origin, d[sel], t_min)
    return t


def _boxes(scene: Scene, li: np.ndarray, o: np.ndarray, d: np.ndarray, t_min: float) -> np.ndarray:
    # the ray origin in each box's frame once per box, then per-pair work is the slab test
    cos_all, sin_all = np.cos(scene.box_yaw), np.sin(scene.box_yaw)
    q = o - scene.box_center
    q_local = np.column_stack([cos_all * q[:, 0] + sin_all * q[:, 1], -sin_all * q[:, 0] + cos_all * q[:, 1],
                               q[:, 2]])
    c, s = cos_all[li], sin_all[li]
    ql = q_local[li]
    h = scene.box_half[li]
    dl = (c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2])
    tn = tf = None
    for ax in range(3):
        inv = 1.0 / dl[ax]
        t1 = (-h[:, ax] - ql[:, ax]) * inv
        t2 = (h[:, ax] - ql[:, ax]) * inv
        lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
        tn = lo if tn is None else np.maximum(tn, lo)
        tf = hi if tf is None else np.minimum(tf, hi)
    return np.where((tn <= tf) & (tn > t_min), tn, np.inf)


def _cylinders(scene: Scene, li: np.ndarray, o: np.ndarray, d: np.ndarray, t_min: float) -> np.ndarray:
    qx, qy = o[0] - scene.cyl_xy[li, 0], o[1] - scene.cyl_xy[li, 1]
    r2 = scene.cyl_r[li] ** 2
    z0, z1 = scene.cyl_z[li, 0], scene.cyl_z[li, 1]
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = qx * d[:, 0] + qy * d[:, 1]
    cc = qx * qx + qy * qy - r2
    disc = b * b - a * cc
    ts = (-b - np.sqrt(disc)) / a
    zs = o[2] + ts * d[:, 2]
    t = np.where((disc >= 0) & (a > 0) & (cc > 0) & (zs >= z0) & (zs <= z1), ts, np.inf)
    for zc, above in ((z1, True), (z0, False)):
        tc = (zc - o[2]) / d[:, 2]
        px, py = qx + tc * d[:, 0], qy + tc * d[:, 1]
        ok = (px * px + py * py <= r2) & ((o[2] > zc) if above else (o[2] < zc))
        t = np.where(ok & (tc < t), tc, t)
    return np.where(t > t_min, t, np.inf)


def _ellipsoids(scene: Scene, li: np.ndarray, o: np.ndarray, d: np.ndarray, t_min: float) -> np.ndarray:
    ax = scene.ell_axes[li]
    q = (o - scene.ell_center[li]) / ax
    v = d / ax
    a = np.einsum("ij,ij->i", v, v)
    b = np.einsum("ij,ij->i", q, v)
    cc = np.einsum("ij,ij->i", q, q) - 1.0
    disc = b * b - a * cc
    t = (-b - np.sqrt(disc)) / a
    return np.where((disc >= 0) & (cc > 0) & (t > t_min), t, np.inf)


def intersect_ground(ground: Ground, origin: np.ndarray, d: np.ndarray, t_min: float,
                     t_max: np.ndarray, samples: int = 4, refine: int = 8) -> np.ndarray:
    """First crossing ``[N]`` of rays ``origin + t d [N, 3]`` with the ground in ``(t_min, t_max]``
    (``t_max [N]`` or scalar); ``inf`` where none.

    Relative to the ground's plane a ray has height ``z'(t) = z'0 + t dz'``, and the waves stay
    within ``+-A`` of the plane with slope at most ``G``, so a crossing lies where ``|z'| <= A``.
    Rays with ``dz' < -G |d_xy|`` cross exactly once there: that bracket is refined directly.
    Others (near-horizontal, e.g. towards a hill) sample the bracket every 1/12 of the shortest
    wavelength and keep the first sign change. Brackets are refined with the Illinois variant of regula falsi (superlinear).
    """
    n = len(d)
    t_max = np.broadcast_to(np.asarray(t_max, np.float64), (n,))
    out = np.full(n, np.inf)
    ox, oy, oz = (float(v) for v in origin)
    amp, slope = ground.wave_bounds()
    amp = max(amp, 1e-6)  # a flat ground still needs a (tiny) bracket
    z0 = oz - float(ground.plane(ox, oy))  # height above the plane
    dz = d[:, 2] - ground.slope[0] * d[:, 0] - ground.slope[1] * d[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_enter = np.where(dz < 0, (z0 - amp) / -dz, np.where(z0 <= amp, 0.0, np.inf))
        t_leave = np.where(dz < 0, (z0 + amp) / -dz, np.where(dz > 0, (amp - z0) / dz, np.inf))
    lo = np.maximum(t_enter, t_min)
    hi = np.minimum(t_leave, t_max)
    cand = np.flatnonzero(lo < hi)
    if cand.size == 0:
        return out
    lo, hi = lo[cand], hi[cand]

    def h(idx, t):  # height of the ray above the ground at distance t (rays idx)
        return oz + t * d[idx, 2] - ground.height(ox + t * d[idx, 0], oy + t * d[idx, 1])

    steep = dz[cand] < -1.05 * slope * np.hypot(d[cand, 0], d[cand, 1])
    idx_s, idx_f = cand[steep], cand[~steep]
    parts_idx, parts = [idx_s], [(lo[steep], hi[steep], h(idx_s, lo[steep]), h(idx_s, hi[steep]))]
    if idx_f.size:
        # samples every 1/12 of the shortest wavelength: a crest slipping between two samples is
        # at most A (1 - cos(pi / 12)) ~ 3.4 % of its amplitude above the ray. Rays are grouped by
        # how many samples their bracket needs, so short brackets stay cheap.
        lo_f, hi_f = lo[~steep], hi[~steep]
        if len(ground.waves):
            wavelength = 2 * np.pi / float(np.max(np.hypot(ground.waves[:, 1], ground.waves[:, 2])))
            need = np.ceil((hi_f - lo_f) / (wavelength / 12)) + 1
        else:
            need = np.full(len(lo_f), 2.0)
        n_s = np.clip(2 ** np.ceil(np.log2(np.maximum(need, samples))), samples, 64).astype(np.int64)
        for ns in np.unique(n_s):
            g = np.flatnonzero(n_s == ns)
            ts = lo_f[g, None] + (hi_f - lo_f)[g, None] * np.linspace(0.0, 1.0, int(ns))[None, :]
            hs = h(idx_f[g, None], ts)
            below = hs <= 0
            first = np.argmax(below, axis=1)
            found = below[np.arange(len(g)), first] & (first > 0)
            f = first[found]
            parts_idx.append(idx_f[g[found]])
            parts.append((ts[found, f - 1], ts[found, f], hs[found, f - 1], hs[found, f]))
    idx = np.concatenate(parts_idx)
    a_t, b_t, a_h, b_h = (np.concatenate([p[i] for p in parts]) for i in range(4))
    ok = (a_h > 0) & (b_h <= 0)  # the ray starts above the ground and is below it by the bracket end
    idx, a_t, b_t, a_h, b_h = idx[ok], a_t[ok], b_t[ok], a_h[ok], b_h[ok]
    for _ in range(refine):
        m_t = b_t - b_h * (b_t - a_t) / (b_h - a_h)
        m_h = h(idx, m_t)
        flip = m_h * b_h < 0  # the root lies between b and m: b becomes the other end
        a_t, a_h = np.where(flip, b_t, a_t), np.where(flip, b_h, 0.5 * a_h)
        b_t, b_h = m_t, m_h
        if not len(b_h) or np.max(np.abs(b_h)) < 1e-9:  # converged to well below a micrometre
            break
    out[idx] = np.where(b_h == 0, b_t, b_t - b_h * (b_t - a_t) / (b_h - a_h))
    return out


def cast(scene: Scene, origin: np.ndarray, rot: np.ndarray, grid: RayGrid, t_min: float, t_max: float, *,
         all_hits: bool = False, rng: np.random.Generator | None = None) -> Hits:
    """Cast every ray of ``grid`` from a sensor at ``origin [3]`` with rotation ``rot [3, 3]``
    (sensor->world).

    ``all_hits=False``: the nearest hit per ray; with ``rng``, a hit on a porous primitive
    (``scene.lidar_pass``) is skipped with that probability, so the ray goes on to the next
    surface. ``all_hits=True``: every primitive entry and the ground crossing, sorted by ray and
    range (for radar penetration).
    """
    d_world = (rot @ grid.directions.T).T  # BLAS path (see ego.rotate)
    prim, ray = candidate_pairs(scene, origin, rot, grid, t_max)
    t = intersect(scene, prim, origin, d_world[ray], t_min)
    ok = t <= t_max
    if rng is not None and not all_hits:
        # independent per (ray, primitive) pass-through of porous surfaces (leaves, wire fences)
        passes = scene.lidar_pass[prim]
        ok &= ~(rng.random(len(prim)) < passes)
    prim, ray, t = prim[ok], ray[ok], t[ok]
    n = grid.num_rays
    if all_hits:
        tg = intersect_ground(scene.ground, origin, d_world, t_min, t_max)
        g = np.flatnonzero(np.isfinite(tg))
        ray = np.concatenate([ray, g])
        t = np.concatenate([t, tg[g]])
        prim = np.concatenate([prim, np.full(g.size, GROUND_ID, np.int64)])
        order = np.lexsort((t, ray))
        return Hits(ray[order], t[order], prim[order], d_world[ray[order]])
    best = np.full(n, np.inf)
    np.minimum.at(best, ray, t)
    best_prim = np.full(n, GROUND_ID, np.int64)
    win = t == best[ray]
    best_prim[ray[win]] = prim[win]
    tg = intersect_ground(scene.ground, origin, d_world, t_min, np.minimum(best, t_max))
    ground_first = tg < best
    best = np.where(ground_first, tg, best)
    best_prim[ground_first] = GROUND_ID
    rays = np.flatnonzero(np.isfinite(best))
    return Hits(rays, best[rays], best_prim[rays], d_world[rays])


def labels_of(scene: Scene, prim: np.ndarray) -> np.ndarray:
    """``[H]`` uint8 semantic label of hit primitives (ground for :data:`GROUND_ID`)."""
    return np.where(prim == GROUND_ID, GROUND, scene.label[np.maximum(prim, 0)]).astype(np.uint8)


def normals(scene: Scene, prim: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``[H, 3]`` outward unit surface normals (world) at surface points ``p [H, 3]`` of ``prim [H]``."""
    nb, nc, _ = scene.counts
    out = np.empty((len(prim), 3))
    sel = np.flatnonzero(prim == GROUND_ID)
    if sel.size:
        gx, gy = scene.ground.gradient(p[sel, 0], p[sel, 1])
        inv = 1.0 / np.sqrt(1.0 + gx * gx + gy * gy)
        out[sel, 0], out[sel, 1], out[sel, 2] = -gx * inv, -gy * inv, inv
    sel = np.flatnonzero((prim >= 0) & (prim < nb))
    if sel.size:
        li = prim[sel]
        c, s = np.cos(scene.box_yaw)[li], np.sin(scene.box_yaw)[li]
        q = p[sel] - scene.box_center[li]
        qx, qy, qz = c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1], q[:, 2]
        h = scene.box_half[li]
        rx, ry, rz = np.abs(qx) / h[:, 0], np.abs(qy) / h[:, 1], np.abs(qz) / h[:, 2]
        on_x = (rx >= ry) & (rx >= rz)  # the face the point is on: the largest normalized coordinate
        on_y = ~on_x & (ry >= rz)
        nx = np.where(on_x, np.sign(qx), 0.0)
        ny = np.where(on_y, np.sign(qy), 0.0)
        out[sel, 0], out[sel, 1] = c * nx - s * ny, s * nx + c * ny
        out[sel, 2] = np.where(on_x | on_y, 0.0, np.sign(qz))
    sel = np.flatnonzero((prim >= nb) & (prim < nb + nc))
    if sel.size:
        li = prim[sel] - nb
        q = p[sel, :2] - scene.cyl_xy[li]
        rho = np.linalg.norm(q, axis=1)
        d_top = np.abs(p[sel, 2] - scene.cyl_z[li, 1])
        d_bot = np.abs(p[sel, 2] - scene.cyl_z[li, 0])
        d_side = np.abs(rho - scene.cyl_r[li])
        n = np.column_stack([q / np.maximum(rho, 1e-12)[:, None], np.zeros(len(li))])
        n[(d_top < d_side) & (d_top <= d_bot)] = (0, 0, 1)
        n[(d_bot < d_side) & (d_bot < d_top)] = (0, 0, -1)
        out[sel] = n
    sel = np.flatnonzero(prim >= nb + nc)
    if sel.size:
        li = prim[sel] - nb - nc
        n = (p[sel] - scene.ell_center[li]) / scene.ell_axes[li] ** 2
        out[sel] = n / np.linalg.norm(n, axis=1, keepdims=True)
    return out
