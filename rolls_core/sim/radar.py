"""4D imaging radar model (frame ``radar``): detections with power and Doppler, not a LiDAR subsample.

Per scan:

1. A jittered grid of rays over the field of view (+-56 deg azimuth, +-15 deg elevation) is
   cast with *all* hits per ray. Vegetation and thin structures are penetrable: a hit behind
   them is still seen, with their penetration loss; the first opaque hit ends the ray.
2. Each hit's power (dB) follows the radar equation for an extended target sampled by one
   ray (footprint area ~ r^2 dOmega): ``snr_ref_db + sigma0_db(class) + n 10 log10(cos
   incidence) - 20 log10(r) - losses``; it is detected with probability
   ``sigmoid((power - threshold) / slope)``, so detection depends on range, incidence angle
   and class RCS.
3. Doppler is the radial velocity of the point relative to the moving radar,
   ``(v_object - v_radar) . u``, u the unit vector radar -> point (negative = approaching).
4. Multipath ghosts: a fraction ``ghost_rate`` of the points are mirror images of detected
   objects across a building facade facing the radar (the reflection point must lie on the
   facade), else across the ground under the object.
5. Measurement noise in range, azimuth, elevation (the vertical smear), Doppler and power;
   uniform clutter in the field of view; the strongest ``max_points`` are kept.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import RadarConfig
from .ego import rotate
from .raycast import GROUND_ID, RayGrid, cast, labels_of, normals
from .world import GROUND, Scene

RADAR_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("power", "<f4"), ("doppler", "<f4")])
TARGET, GHOST, CLUTTER = 0, 1, 2


def radar_grid(cfg: RadarConfig, rng: np.random.Generator) -> RayGrid:
    """Ray grid over the field of view, shifted by a random sub-step each scan (no fixed aliasing)."""
    az_half, el_half = np.deg2rad(cfg.azimuth_fov_deg), np.deg2rad(cfg.elevation_fov_deg)
    az_step, el_step = np.deg2rad(cfg.azimuth_step_deg), np.deg2rad(cfg.elevation_step_deg)
    az = -az_half + (rng.random() + np.arange(int(2 * az_half / az_step))) * az_step
    el = -el_half + (rng.random() + np.arange(int(2 * el_half / el_step))) * el_step
    return RayGrid(el, az, False)


@dataclass
class RadarScan:
    """One radar scan.

    Attributes:
        points: ``[N]`` RADAR_DTYPE measured points (radar frame; power dB, Doppler m/s).
        kind: ``[N]`` int8 TARGET / GHOST / CLUTTER.
        true_xyz: ``[N, 3]`` noise-free position (radar frame; for clutter: the measured one).
        true_doppler: ``[N]`` noise-free Doppler (m/s).
        label: ``[N]`` uint8 class of the object behind each point (0 for clutter).
    """

    points: np.ndarray
    kind: np.ndarray
    true_xyz: np.ndarray
    true_doppler: np.ndarray
    label: np.ndarray


def _group_exclusive_cumsum(values: np.ndarray, new_group: np.ndarray) -> np.ndarray:
    """Per-group exclusive prefix sum of ``values`` (groups start where ``new_group``)."""
    c = np.cumsum(values) - values
    start = np.flatnonzero(new_group)
    gid = np.cumsum(new_group) - 1
    return c - c[start][gid]


def _spherical(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r = np.linalg.norm(p, axis=1)
    return r, np.arctan2(p[:, 1], p[:, 0]), np.arcsin(np.clip(p[:, 2] / np.maximum(r, 1e-9), -1, 1))


def _cartesian(r, az, el) -> np.ndarray:
    return np.column_stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)])


def _in_fov(p: np.ndarray, cfg: RadarConfig) -> np.ndarray:
    r, az, el = _spherical(p)
    return ((r >= cfg.min_range) & (r <= cfg.max_range) & (np.abs(az) <= np.deg2rad(cfg.azimuth_fov_deg))
            & (np.abs(el) <= np.deg2rad(cfg.elevation_fov_deg)))


def facade_planes(scene: Scene, origin: np.ndarray, max_range: float, min_area: float = 20.0):
    """Vertical faces of facade boxes that face ``origin``: centre ``[F, 3]``, outward normal
    ``[F, 3]``, in-plane unit tangent ``[F, 3]``, half width ``[F]``, z range ``[F, 2]`` (world)."""
    fb = np.flatnonzero(scene.facade[: scene.counts[0]])
    if fb.size == 0:
        return None
    c, h, yaw = scene.box_center[fb], scene.box_half[fb], scene.box_yaw[fb]
    ex = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)])
    ey = np.column_stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)])
    centres, nrm, tan, half_w, zr = [], [], [], [], []
    for axis, other, hn, hw in ((ex, ey, h[:, 0], h[:, 1]), (ey, ex, h[:, 1], h[:, 0])):
        for sign in (-1.0, 1.0):
            n = sign * axis
            centres.append(c + n * hn[:, None])
            nrm.append(n)
            tan.append(other)
            half_w.append(hw)
            zr.append(np.column_stack([c[:, 2] - h[:, 2], c[:, 2] + h[:, 2]]))
    centres, nrm, tan = np.concatenate(centres), np.concatenate(nrm), np.concatenate(tan)
    half_w, zr = np.concatenate(half_w), np.concatenate(zr)
    facing = np.einsum("ij,ij->i", origin - centres, nrm) > 0
    near = np.linalg.norm(centres - origin, axis=1) < max_range
    big = 2 * half_w * (zr[:, 1] - zr[:, 0]) >= min_area
    keep = facing & near & big
    if not keep.any():
        return None
    return centres[keep], nrm[keep], tan[keep], half_w[keep], zr[keep]


def simulate_radar(scene: Scene, origin: np.ndarray, rot: np.ndarray, v_radar: np.ndarray, cfg: RadarConfig,
                   attenuation_db_per_km: float, rng: np.random.Generator) -> RadarScan:
    """Scan ``scene`` from a radar at ``origin [3]``, rotation ``rot [3, 3]`` (radar->world),
    moving with world velocity ``v_radar [3]`` (m/s). Random draws do not depend on the weather."""
    grid = radar_grid(cfg, rng)
    hits = cast(scene, origin, rot, grid, cfg.min_range, cfg.max_range, all_hits=True)
    # penetration: hits up to the first opaque one, attenuated by the penetrable ones before
    loss = np.where(hits.prim == GROUND_ID, np.inf, scene.radar_loss_db[np.maximum(hits.prim, 0)])
    opaque = ~np.isfinite(loss)
    new = np.ones(len(hits.ray), bool)
    new[1:] = hits.ray[1:] != hits.ray[:-1]
    seen = _group_exclusive_cumsum(opaque.astype(np.int64), new) == 0
    loss_before = _group_exclusive_cumsum(np.where(opaque, 0.0, loss), new)
    ray, t, prim, loss_before = hits.ray[seen], hits.t[seen], hits.prim[seen], loss_before[seen]

    d_s = grid.directions[ray]
    d_w = hits.d_world[seen]
    p_w = origin + t[:, None] * d_w
    cos_inc = np.clip(np.abs(np.einsum("ij,ij->i", normals(scene, prim, p_w), d_w)), 1e-3, 1.0)
    rcs = np.where(prim == GROUND_ID, scene.ground.rcs_db, scene.rcs_db[np.maximum(prim, 0)])
    # extended targets fill the ray's footprint (area ~ r^2 dOmega), so power falls as r^-2, not r^-4
    power_true = (cfg.snr_ref_db + rcs + cfg.incidence_exponent * 10 * np.log10(cos_inc) - 20 * np.log10(t)
                  - loss_before - 2e-3 * attenuation_db_per_km * t)
    u_det = rng.random(len(t))
    power = power_true + rng.normal(0, cfg.power_noise_db, len(t))
    det = u_det < 1.0 / (1.0 + np.exp(-(power - cfg.detection_threshold_db) / cfg.detection_slope_db))
    p_true = d_s[det] * t[det, None]
    v_obj = np.where((prim[det] == GROUND_ID)[:, None], 0.0, scene.velocity[np.maximum(prim[det], 0)])
    dop_true = np.einsum("ij,ij->i", v_obj - v_radar, d_w[det])
    label = labels_of(scene, prim[det])
    power = power[det]
    n_t = len(t[det])

    # multipath ghosts, mirrored in the world frame then brought back to the radar frame
    ghost_n = int(rng.binomial(n_t, cfg.ghost_rate / (1.0 - cfg.ghost_rate))) if n_t else 0
    order = rng.permutation(n_t)
    pick_f = rng.random(n_t)
    g_xyz, g_src = _ghosts(scene, origin, rot, p_true, label, order, pick_f, ghost_n, cfg)

    # measurement noise in spherical coordinates
    xyz_all = np.vstack([p_true, g_xyz])
    n_all = len(xyz_all)
    r, az, el = _spherical(xyz_all)
    r = r + rng.normal(0, cfg.range_noise, n_all)
    az = az + rng.normal(0, np.deg2rad(cfg.azimuth_noise_deg), n_all)
    el = el + rng.normal(0, np.deg2rad(cfg.elevation_noise_deg), n_all)
    meas = _cartesian(r, az, el)
    dop_t_all = np.concatenate([dop_true, dop_true[g_src]])
    dop = dop_t_all + rng.normal(0, cfg.doppler_noise, n_all)
    pw = np.concatenate([power, power[g_src] - cfg.ghost_loss_db])
    kind = np.concatenate([np.full(n_t, TARGET, np.int8), np.full(len(g_src), GHOST, np.int8)])
    lab = np.concatenate([label, label[g_src]])

    # uniform clutter (false alarms) in the field of view
    n_c = int(rng.poisson(cfg.clutter_per_scan))
    c_xyz = _cartesian(rng.uniform(cfg.min_range, cfg.max_range, n_c),
                       rng.uniform(-1, 1, n_c) * np.deg2rad(cfg.azimuth_fov_deg),
                       rng.uniform(-1, 1, n_c) * np.deg2rad(cfg.elevation_fov_deg))
    c_pw = cfg.detection_threshold_db + rng.exponential(3.0, n_c)
    c_dop = rng.uniform(-20.0, 20.0, n_c)

    xyz = np.vstack([meas, c_xyz])
    true_xyz = np.vstack([xyz_all, c_xyz])
    pw = np.concatenate([pw, c_pw])
    dop = np.concatenate([dop, c_dop])
    dop_true_out = np.concatenate([dop_t_all, c_dop])
    kind = np.concatenate([kind, np.full(n_c, CLUTTER, np.int8)])
    lab = np.concatenate([lab, np.zeros(n_c, np.uint8)])
    if len(pw) > cfg.max_points:  # the sensor reports its strongest detections
        keep = np.sort(np.argsort(-pw, kind="stable")[: cfg.max_points])
        xyz, true_xyz, pw, dop, dop_true_out, kind, lab = (a[keep] for a in
                                                           (xyz, true_xyz, pw, dop, dop_true_out, kind, lab))
    pts = np.empty(len(pw), RADAR_DTYPE)
    pts["x"], pts["y"], pts["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    pts["power"], pts["doppler"] = pw, dop
    return RadarScan(pts, kind, true_xyz, dop_true_out, lab)


def _ghosts(scene: Scene, origin: np.ndarray, rot: np.ndarray, p_true: np.ndarray, label: np.ndarray,
            order: np.ndarray, pick: np.ndarray, count: int, cfg: RadarConfig) -> tuple[np.ndarray, np.ndarray]:
    """Mirror images of ``count`` detections (tried in ``order``): ``xyz [G, 3]`` radar frame and
    the index of each ghost's source detection ``[G]``."""
    if count == 0 or len(p_true) == 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    cand = order[label[order] != GROUND]
    p_w = rotate(p_true[cand], rot) + origin
    mirrored = np.full((len(cand), 3), np.nan)
    planes = facade_planes(scene, origin, cfg.max_range)
    if planes is not None:
        centres, nrm, tan, half_w, zr = planes
        f = np.minimum((pick[cand] * len(centres)).astype(np.int64), len(centres) - 1)
        dist = np.einsum("ij,ij->i", p_w - centres[f], nrm[f])
        img = p_w - 2 * dist[:, None] * nrm[f]
        # the bounce point (radar -> image segment meets the facade plane) must be on the facade
        den = np.einsum("ij,ij->i", img - origin, nrm[f])
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = np.einsum("ij,ij->i", centres[f] - origin, nrm[f]) / den
        bounce = origin + lam[:, None] * (img - origin)
        on = (np.abs(np.einsum("ij,ij->i", bounce - centres[f], tan[f])) <= half_w[f]) & \
             (bounce[:, 2] >= zr[f, 0]) & (bounce[:, 2] <= zr[f, 1]) & (dist > 0.3) & (lam > 0) & (lam < 1)
        mirrored[on] = img[on]
    g = scene.ground.height(p_w[:, 0], p_w[:, 1])
    above = p_w[:, 2] - g
    use_ground = np.isnan(mirrored[:, 0]) & (above > 0.3)
    mirrored[use_ground] = np.column_stack([p_w[use_ground, :2], 2 * g[use_ground] - p_w[use_ground, 2]])
    ok = ~np.isnan(mirrored[:, 0])
    local = rotate(mirrored - origin, rot.T)
    ok &= np.where(ok, _in_fov(np.nan_to_num(local), cfg), False)
    sel = np.flatnonzero(ok)[:count]
    return local[sel], cand[sel]
