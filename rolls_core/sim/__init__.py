"""Simulator: paired 4D radar / LiDAR scans in procedural worlds, clear and degraded weather.

Public API (docs/contracts.md): :class:`SimConfig` and :func:`simulate_bag`. The sensor models
(:mod:`.lidar`, :mod:`.radar`), worlds (:mod:`.world`, :mod:`.scenarios`) and the ray caster
(:mod:`.raycast`) are importable for tests and tools. Simulator-only dependencies (tqdm,
matplotlib; embreex/trimesh for the benchmark comparison) are imported only in here.
"""
from .config import EgoConfig, Extrinsic, LidarConfig, RadarConfig, SimConfig, WeatherConfig
from .simulate import Simulator, load_sim_config, simulate_bag

__all__ = ["EgoConfig", "Extrinsic", "LidarConfig", "RadarConfig", "SimConfig", "Simulator", "WeatherConfig",
           "load_sim_config", "simulate_bag"]
