"""Simulated radars after real sensors: ``SimConfig.radar_preset`` / ``rolls simulate --radar``.

A preset sets the :class:`RadarConfig` numbers of one sensor (field of view, range, ray grid and
so density, elevation noise, at most how many points) and how its bag cloud is written: the
power and Doppler field names and the power unit of the matching input-side preset
(:data:`rolls_core.sensors.BUILTIN`), so that decoding the bag through that preset
(``data.sensor`` / ``--sensor``) brings the power back onto the model's scale exactly.

Numbers the input side already holds are read from there (one home): the azimuth half angle
(``azimuth_half_deg``), the elevation noise (``elevation_sigma_deg``). ``default`` is the
simulator's own radar, unchanged (field ``power`` in dB SNR, as the ``sim`` sensor preset).

A preset's numbers replace the :class:`RadarConfig` defaults only: a ``radar.*`` value set to
anything else (``--set radar.max_points=500``) wins over the preset.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np

from ..errors import RollsError
from ..sensors import BUILTIN, SensorPreset
from .config import RADAR_PRESET_NAMES, RadarConfig
from .radar import RADAR_DTYPE


@dataclass(frozen=True)
class RadarPreset:
    """One simulated sensor.

    Attributes:
        name: the ``--radar`` name.
        sensor: the :data:`rolls_core.sensors.BUILTIN` preset its bag is written for.
        radar: :class:`RadarConfig` fields this sensor sets (besides the azimuth half angle and
            elevation noise, which come from ``sensor``).
        target_points: median points per scan it aims at (the sensor preset's ``typical_points``
            p50 where measured, else this figure).
        source: where the numbers come from.
    """

    name: str
    sensor: str
    radar: dict = field(default_factory=dict)
    target_points: float | None = None
    source: str = ""

    def sensor_preset(self) -> SensorPreset:
        return BUILTIN[self.sensor]

    def points_p50(self) -> float:
        """The median points per scan this preset aims at."""
        typical = self.sensor_preset().typical_points
        return float(typical[1]) if typical is not None else float(self.target_points)


RADAR_PRESETS: dict[str, RadarPreset] = {p.name: p for p in (
    RadarPreset("default", "sim", {}, None,
                "the simulator's own 4D radar (+-56 x +-15 deg, 100 m, 0.4 x 1.0 deg rays, at most 3000 points)"),
    RadarPreset("ti_iwr6843", "ti_iwr6843",
                {"elevation_fov_deg": 20.0, "max_range": 25.0, "azimuth_step_deg": 6.0, "elevation_step_deg": 6.5,
                 "azimuth_noise_deg": 2.0, "range_noise": 0.05, "clutter_per_scan": 3.0, "max_points": 100},
                None, "TI IWR6843 ISK: +-60 deg azimuth, coarse elevation (412 handheld scans spread -30 to "
                      "+20 deg, p50 41 points per scan); 25 m outdoors; ti_mmwave_rospkg fields intensity, velocity"),
    RadarPreset("conti_ars548", "conti_ars548",
                {"elevation_fov_deg": 14.0, "max_range": 300.0, "azimuth_step_deg": 1.2, "elevation_step_deg": 1.3,
                 "azimuth_noise_deg": 0.3, "clutter_per_scan": 20.0, "max_points": 800},
                800.0, "Continental ARS548 datasheet: +-60 x +-14 deg, 300 m, at most 800 detections per cycle "
                       "(about 800 per scan on the road); ars548_ros fields RCS (dBsm), v"),
    RadarPreset("oculii_eagle", "oculii_eagle",
                {"elevation_fov_deg": 20.0, "max_range": 200.0, "azimuth_step_deg": 0.5, "elevation_step_deg": 0.8,
                 "azimuth_noise_deg": 0.4, "clutter_per_scan": 60.0, "max_points": 8000},
                4000.0, "Oculii Eagle: 120 x 40 deg field of view, a point cloud of a few thousand points per "
                        "scan (MSC-RAD4R, NTU4DRadLM); fields snr_db, doppler"),
    RadarPreset("zf_frgen21", "zf_frgen21",
                {"elevation_fov_deg": 15.0, "max_range": 100.0, "azimuth_step_deg": 2.0, "elevation_step_deg": 2.0,
                 "azimuth_noise_deg": 0.8, "clutter_per_scan": 15.0, "max_points": 600},
                None, "ZF FRGen21 as in View-of-Delft: +-60 deg azimuth, elevation -8 / +8 deg (p5 / p95), "
                      "p50 300 points per scan; fields rcs (dBsm), v_r"),
)}
assert tuple(sorted(RADAR_PRESETS)) == tuple(sorted(RADAR_PRESET_NAMES)), "config.RADAR_PRESET_NAMES is out of date"


def radar_preset(name: str) -> RadarPreset:
    """The preset of that name; :class:`RollsError` naming the known ones."""
    if name not in RADAR_PRESETS:
        raise RollsError(f"radar_preset must be one of {', '.join(RADAR_PRESETS)}, got {name!r}")
    return RADAR_PRESETS[name]


def preset_radar_config(name: str, radar: RadarConfig) -> RadarConfig:
    """``radar`` with preset ``name``'s numbers in every field still at its :class:`RadarConfig`
    default (``default``: ``radar`` itself, the very object)."""
    preset = radar_preset(name)
    if name == "default":
        return radar
    sensor = preset.sensor_preset()
    numbers = {**preset.radar, "azimuth_fov_deg": float(sensor.azimuth_half_deg),
               "elevation_noise_deg": float(sensor.elevation_sigma_deg)}
    base = RadarConfig()
    keep = {f.name for f in fields(RadarConfig) if getattr(radar, f.name) != getattr(base, f.name)}
    out = replace(radar, **{k: v for k, v in numbers.items() if k not in keep})
    out.validate()
    return out


def cloud_dtype(name: str) -> np.dtype:
    """The bag's radar point dtype for preset ``name``: x y z, then the sensor's first power and
    Doppler field names (float32)."""
    if name == "default":
        return RADAR_DTYPE
    s = radar_preset(name).sensor_preset()
    return np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), (s.power_fields[0], "<f4"),
                     (s.doppler_fields[0], "<f4")])


def to_sensor_cloud(points: np.ndarray, name: str) -> np.ndarray:
    """``points [N]`` RADAR_DTYPE (power on the model's scale) -> ``[N]`` :func:`cloud_dtype`
    with power in the sensor's own unit: the inverse of :meth:`SensorPreset.to_model_power`,
    Doppler divided by its ``doppler_scale``."""
    if name == "default":
        return points
    s = radar_preset(name).sensor_preset()
    dt = cloud_dtype(name)
    out = np.empty(len(points), dt)
    for c in "xyz":
        out[c] = points[c]
    u = (points["power"].astype(np.float64) - s.power_offset_db) / s.power_scale
    if s.power_unit == "linear":
        u = 10.0 ** (u / 10.0)
    out[dt.names[3]] = np.clip(u, *s.power_range)  # the sensor's own range, as its decoder expects
    out[dt.names[4]] = points["doppler"] / np.float32(s.doppler_scale)
    return out
