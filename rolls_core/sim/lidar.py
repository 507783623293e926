"""OS1-128-like spinning LiDAR with a link-budget detection model and fog / smoke.

Frame ``lidar``. A scan is cast from one pose (no motion distortion). Each ray's nearest
surface (porous canopies and wire fences let a fraction of rays through) is detected with
probability ``sigmoid(margin_db / detection_slope_db)``, see :func:`lidar_margin_db`;
range noise is Gaussian; a fraction ``dropout`` of returns is lost at random. Weather
reuses the same random draws, so the weather scan is the clean scan minus the returns the
extinction kills (``u < Pd_weather <= Pd_clear``) plus aerosol backscatter near the sensor,
with intensities scaled by the two-way transmission.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .config import LidarConfig
from .raycast import GROUND_ID, RayGrid, cast, labels_of, normals
from .world import Scene

LIDAR_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"),
                        ("label", "u1")])


def lidar_grid(cfg: LidarConfig) -> RayGrid:
    """Beams uniform in elevation (ring 0 lowest), azimuth steps over 360 deg from -180 deg."""
    el = np.deg2rad(np.linspace(cfg.fov_down_deg, cfg.fov_up_deg, cfg.beams))
    az = -np.pi + np.arange(cfg.azimuth_steps) * (2 * np.pi / cfg.azimuth_steps)
    return RayGrid(el, az, True)


def extinction(visibility_m: float) -> float:
    """LiDAR extinction coefficient ``alpha`` (1/m) from meteorological visibility (Koschmieder)."""
    return 0.0 if not math.isfinite(visibility_m) else 3.912 / visibility_m


def lidar_margin_db(r: np.ndarray, reflectivity: np.ndarray, cos_inc: np.ndarray, alpha: float,
                    cfg: LidarConfig) -> np.ndarray:
    """Detection margin (dB) of a Lambertian target: received power over the threshold that a
    target of ``ref_reflectivity`` at normal incidence reaches exactly at ``max_range``."""
    r = np.maximum(r, 1e-3)
    return (10 * np.log10(reflectivity * cos_inc * cfg.max_range ** 2 / (cfg.ref_reflectivity * r ** 2))
            - 20.0 / math.log(10) * alpha * r)


def detection_probability(margin_db: np.ndarray, slope_db: float) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(margin_db / slope_db, -60, 60)))


@dataclass
class LidarScan:
    """One simulated LiDAR scan (``lidar`` frame).

    Attributes:
        clean: ``[N]`` LIDAR_DTYPE points without weather.
        weather: ``[M]`` LIDAR_DTYPE points with the configured weather (== clean for ``clear``).
        clean_prim: ``[N]`` int64 primitive hit by each clean point (-1 ground).
        clean_range_true: ``[N]`` float64 noise-free range (m).
        clean_margin_db: ``[N]`` clear-weather detection margin of each clean point (dB).
        clean_margin_weather_db: ``[N]`` detection margin of each clean point under the weather.
        weather_backscatter: ``[M]`` bool, the point is aerosol backscatter (label 0).
    """

    clean: np.ndarray
    weather: np.ndarray
    clean_prim: np.ndarray
    clean_range_true: np.ndarray
    clean_margin_db: np.ndarray
    clean_margin_weather_db: np.ndarray
    weather_backscatter: np.ndarray


def _points(d_sensor: np.ndarray, r: np.ndarray, intensity: np.ndarray, ring: np.ndarray,
            label: np.ndarray) -> np.ndarray:
    out = np.empty(len(r), LIDAR_DTYPE)
    xyz = d_sensor * r[:, None]
    out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    out["intensity"], out["ring"], out["label"] = intensity, ring, label
    return out


def simulate_lidar(scene: Scene, origin: np.ndarray, rot: np.ndarray, cfg: LidarConfig, grid: RayGrid,
                   weather: tuple[float, float, float, float], rng: np.random.Generator) -> LidarScan:
    """Scan ``scene`` from a LiDAR at ``origin [3]`` with rotation ``rot [3, 3]`` (lidar->world).

    ``weather`` is ``SimConfig.weather_params()``. Random draws do not depend on the weather.
    """
    hits = cast(scene, origin, rot, grid, cfg.min_range, cfg.max_range, rng=rng)
    n_rays = grid.num_rays
    d_s = grid.directions[hits.ray]
    d_w = hits.d_world
    p_w = origin + hits.t[:, None] * d_w
    cos_inc = np.clip(np.abs(np.einsum("ij,ij->i", normals(scene, hits.prim, p_w), d_w)), 1e-3, 1.0)
    refl = np.where(hits.prim == GROUND_ID, scene.ground.reflectivity, scene.reflectivity[np.maximum(hits.prim, 0)])
    label = labels_of(scene, hits.prim)
    ring = (hits.ray // grid.shape[1]).astype(np.uint16)
    u = rng.random(len(hits.t))
    lost = rng.random(len(hits.t)) < cfg.dropout
    r = hits.t + rng.normal(0.0, cfg.range_noise, len(hits.t))
    margin_clear = lidar_margin_db(hits.t, refl, cos_inc, 0.0, cfg)
    keep = (u < detection_probability(margin_clear, cfg.detection_slope_db)) \
        & ~lost & (r >= cfg.min_range) & (r <= cfg.max_range)
    intensity = np.minimum(255.0 * refl * cos_inc, 255.0)
    clean = _points(d_s[keep], r[keep], intensity[keep], ring[keep], label[keep])

    visibility, bs_prob, bs_scale, _ = weather
    alpha = extinction(visibility)
    margin_w = margin_clear - 20.0 / math.log(10) * alpha * hits.t
    keep_w = keep & (u < detection_probability(margin_w, cfg.detection_slope_db))
    # aerosol backscatter: the first return of the beam when it comes before the surface return
    bs_rays = np.zeros(0, np.int64)
    if bs_prob > 0:
        bs_rays = np.flatnonzero(rng.random(n_rays) < bs_prob)
    bs_range = cfg.min_range + rng.gamma(2.0, bs_scale, bs_rays.size)
    bs_int = rng.uniform(1.0, 6.0, bs_rays.size)
    surface_r = np.full(n_rays, np.inf)
    surface_r[hits.ray[keep_w]] = r[keep_w]
    first = bs_range < surface_r[bs_rays]
    bs_rays, bs_range, bs_int = bs_rays[first], bs_range[first], bs_int[first]
    replaced = np.zeros(n_rays, bool)
    replaced[bs_rays] = True
    keep_w &= ~replaced[hits.ray]
    weather_pts = np.concatenate([
        _points(d_s[keep_w], r[keep_w], (intensity * np.exp(-2 * alpha * r))[keep_w], ring[keep_w], label[keep_w]),
        _points(grid.directions[bs_rays], bs_range, bs_int, (bs_rays // grid.shape[1]).astype(np.uint16),
                np.zeros(bs_rays.size, np.uint8)),
    ])
    flag = np.concatenate([np.zeros(int(keep_w.sum()), bool), np.ones(bs_rays.size, bool)])
    order = np.argsort(np.concatenate([hits.ray[keep_w], bs_rays]), kind="stable")  # scan order
    return LidarScan(clean, weather_pts[order], hits.prim[keep], hits.t[keep], margin_clear[keep], margin_w[keep],
                     flag[order])
