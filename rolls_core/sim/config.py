"""Simulator configuration: dataclasses loadable with :func:`rolls_core.config.from_dict`.

All lengths in metres, angles in degrees (config) / radians (code), rates in Hz, times in
seconds. Extrinsics are ``base_link -> sensor``: translation ``xyz`` and roll-pitch-yaw ``rpy``
(degrees, applied as R = Rz(yaw) Ry(pitch) Rx(roll)). base_link lies on the ground under the ego
(= base_footprint), so an extrinsic's z is the sensor's mount height above the ground.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from ..errors import RollsError

SCENARIOS = ("urban", "loop", "rural", "suburb", "parking", "industrial", "open", "mixed")
# the simulated radars of presets.RADAR_PRESETS (named here so that config needs no import of them)
RADAR_PRESET_NAMES = ("default", "ti_iwr6843", "conti_ars548", "oculii_eagle", "zf_frgen21")
WEATHERS = ("clear", "fog", "smoke")


def _positive(where: str, **values: float) -> None:
    for name, v in values.items():
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise RollsError(f"{where}.{name} must be a positive number, got {v!r}")


def _fraction(where: str, **values: float) -> None:
    for name, v in values.items():
        if not (0.0 <= v <= 1.0):
            raise RollsError(f"{where}.{name} must be in [0, 1], got {v!r}")


@dataclass
class LidarConfig:
    """An OS1-128-like spinning LiDAR.

    Beams are uniform in elevation over ``[fov_down_deg, fov_up_deg]``; ``ring`` 0 is the
    lowest beam. Detection follows a link budget: a target of reflectivity ``rho`` at
    incidence cosine ``c`` and range ``r`` has margin
    ``10 log10(rho c T^2 R^2 / (ref_reflectivity r^2))`` dB, ``T^2 = exp(-2 alpha r)``,
    ``R = max_range``; the return is detected with probability ``sigmoid(margin / detection_slope_db)``.
    """

    beams: int = 128
    azimuth_steps: int = 1024
    fov_up_deg: float = 22.5
    fov_down_deg: float = -22.5
    min_range: float = 0.3
    max_range: float = 120.0
    range_noise: float = 0.02
    dropout: float = 0.01
    rate_hz: float = 10.0
    ref_reflectivity: float = 0.08
    detection_slope_db: float = 1.0

    def validate(self) -> None:
        _positive("lidar", beams=self.beams, azimuth_steps=self.azimuth_steps, min_range=self.min_range,
                  max_range=self.max_range, rate_hz=self.rate_hz, ref_reflectivity=self.ref_reflectivity,
                  detection_slope_db=self.detection_slope_db)
        if self.range_noise < 0:
            raise RollsError(f"lidar.range_noise must be >= 0, got {self.range_noise}")
        if self.max_range <= self.min_range:
            raise RollsError("lidar: max_range must exceed min_range")
        if not (-90 < self.fov_down_deg < self.fov_up_deg < 90):
            raise RollsError("lidar: need -90 < fov_down_deg < fov_up_deg < 90")
        _fraction("lidar", dropout=self.dropout)


@dataclass
class RadarConfig:
    """A 4D imaging radar (automotive 77 GHz class).

    The sensor is sampled with a grid of rays (``azimuth_step_deg`` x ``elevation_step_deg``,
    jittered each scan) over the field of view. Each surface hit has
    ``power = snr_ref_db + sigma0_db(class) + incidence_exponent * 10 log10(cos) - 20 log10(r)
    - penetration losses - weather`` (dB; an extended target filling the ray's footprint, so
    ``snr_ref_db`` holds the ray's solid angle at the default steps) and is detected with probability
    ``sigmoid((power - detection_threshold_db) / detection_slope_db)``. Measurement noise is
    Gaussian in range, azimuth, elevation, Doppler and power. Ghosts are mirror images across
    large flat surfaces (building facades, else the ground); clutter is uniform in the field
    of view. At most ``max_points`` (strongest) points are reported.
    """

    azimuth_fov_deg: float = 56.0
    elevation_fov_deg: float = 15.0
    azimuth_step_deg: float = 0.4
    elevation_step_deg: float = 1.0
    min_range: float = 0.5
    max_range: float = 100.0
    range_noise: float = 0.1
    azimuth_noise_deg: float = 0.5
    elevation_noise_deg: float = 1.5
    doppler_noise: float = 0.1
    power_noise_db: float = 1.0
    snr_ref_db: float = 50.0
    incidence_exponent: float = 1.5
    detection_threshold_db: float = 12.0
    detection_slope_db: float = 2.0
    ghost_rate: float = 0.03
    ghost_loss_db: float = 6.0
    clutter_per_scan: float = 40.0
    max_points: int = 3000
    rate_hz: float = 13.0
    time_offset: float = 0.031

    def validate(self) -> None:
        _positive("radar", azimuth_fov_deg=self.azimuth_fov_deg, elevation_fov_deg=self.elevation_fov_deg,
                  azimuth_step_deg=self.azimuth_step_deg, elevation_step_deg=self.elevation_step_deg,
                  min_range=self.min_range, max_range=self.max_range, rate_hz=self.rate_hz,
                  detection_slope_db=self.detection_slope_db, max_points=self.max_points)
        for name in ("range_noise", "azimuth_noise_deg", "elevation_noise_deg", "doppler_noise",
                     "power_noise_db", "clutter_per_scan", "ghost_loss_db", "time_offset"):
            if getattr(self, name) < 0:
                raise RollsError(f"radar.{name} must be >= 0, got {getattr(self, name)}")
        if self.max_range <= self.min_range:
            raise RollsError("radar: max_range must exceed min_range")
        if self.azimuth_fov_deg >= 180 or self.elevation_fov_deg >= 90:
            raise RollsError("radar: azimuth_fov_deg < 180 and elevation_fov_deg < 90 (half angles)")
        if not (0.0 <= self.ghost_rate < 0.5):
            raise RollsError(f"radar.ghost_rate must be in [0, 0.5), got {self.ghost_rate}")


@dataclass
class WeatherConfig:
    """Degraded weather. ``None`` takes the preset of the chosen weather (:data:`WEATHER_PRESETS`).

    ``visibility_m``: meteorological visibility; LiDAR extinction ``alpha = 3.912 / visibility``
    (Koschmieder). ``backscatter_prob``: chance that a LiDAR beam returns from the aerosol near
    the sensor (range ``min_range + Gamma(2, backscatter_scale_m)``). ``radar_attenuation_db_per_km``:
    one-way radar attenuation (tiny at 77 GHz).
    """

    visibility_m: float | None = None
    backscatter_prob: float | None = None
    backscatter_scale_m: float | None = None
    radar_attenuation_db_per_km: float | None = None


# weather -> (visibility_m, backscatter_prob, backscatter_scale_m, radar dB/km)
WEATHER_PRESETS: dict[str, tuple[float, float, float, float]] = {
    "clear": (math.inf, 0.0, 1.0, 0.0),
    "fog": (40.0, 0.10, 1.2, 0.5),
    "smoke": (20.0, 0.25, 0.8, 1.0),
}


@dataclass
class Extrinsic:
    """``base_link -> sensor``: translation (m) and roll, pitch, yaw (deg)."""

    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class EgoConfig:
    """Ego motion along the road: speed ``v(t) = mean + amplitude sin(2 pi t / period + phase)``
    with mean, amplitude and phase drawn from the seed so that ``v`` stays in
    [min_speed, max_speed] (m/s); ``/odom`` at ``odom_rate_hz``."""

    min_speed: float = 5.0
    max_speed: float = 12.0
    speed_period_s: float = 20.0
    odom_rate_hz: float = 50.0

    def validate(self) -> None:
        _positive("ego", min_speed=self.min_speed, max_speed=self.max_speed,
                  speed_period_s=self.speed_period_s, odom_rate_hz=self.odom_rate_hz)
        if self.max_speed < self.min_speed:
            raise RollsError("ego: max_speed must be >= min_speed")


@dataclass
class SimConfig:
    """Everything one simulated bag depends on; the same config gives the same bag."""

    scenario: str = "urban"
    weather: str = "clear"
    frames: int = 100
    seed: int = 0
    lidar: LidarConfig = field(default_factory=LidarConfig)
    radar: RadarConfig = field(default_factory=RadarConfig)
    weather_model: WeatherConfig = field(default_factory=WeatherConfig)
    ego: EgoConfig = field(default_factory=EgoConfig)
    lidar_extrinsic: Extrinsic = field(default_factory=lambda: Extrinsic((1.1, 0.0, 1.85), (0.4, 1.2, -0.6)))
    radar_extrinsic: Extrinsic = field(default_factory=lambda: Extrinsic((3.6, 0.15, 0.7), (-0.3, -1.5, 0.8)))
    moving_objects: bool = True
    start_time_s: float = 1.7e9
    radar_preset: str = "default"  # a simulated real sensor (presets.RADAR_PRESETS); default: the sim's own radar

    def validate(self) -> None:
        if self.scenario not in SCENARIOS:
            raise RollsError(f"scenario must be one of {list(SCENARIOS)}, got {self.scenario!r}")
        if self.weather not in WEATHERS:
            raise RollsError(f"weather must be one of {list(WEATHERS)}, got {self.weather!r}")
        if not isinstance(self.frames, int) or self.frames < 1:
            raise RollsError(f"frames must be a positive integer, got {self.frames!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise RollsError(f"seed must be a non-negative integer, got {self.seed!r}")
        self.lidar.validate()
        self.radar.validate()
        if self.radar_preset not in RADAR_PRESET_NAMES:
            raise RollsError(f"radar_preset must be one of {list(RADAR_PRESET_NAMES)}, got {self.radar_preset!r}")
        self.ego.validate()
        for name in ("lidar_extrinsic", "radar_extrinsic"):  # base_link lies on the ground
            z = float(getattr(self, name).xyz[2])
            if not (math.isfinite(z) and z > 0):
                raise RollsError(f"{name}.xyz: the mount height z must be > 0 m above the ground, got {z!r}")

    def weather_params(self) -> tuple[float, float, float, float]:
        """``(visibility_m, backscatter_prob, backscatter_scale_m, radar_db_per_km)`` of this run."""
        preset = WEATHER_PRESETS[self.weather]
        w = self.weather_model
        vals = (w.visibility_m, w.backscatter_prob, w.backscatter_scale_m, w.radar_attenuation_db_per_km)
        out = tuple(p if v is None else float(v) for v, p in zip(vals, preset))
        if out[0] <= 0 or not (0 <= out[1] <= 1) or out[2] <= 0 or out[3] < 0:
            raise RollsError(f"weather_model: bad values {out} (visibility > 0, 0 <= backscatter_prob <= 1)")
        return out
