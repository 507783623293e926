"""LiDAR pseudo labels (DESIGN.md section 5): pure functions of (points, sensor origin, rng).

* :func:`occupancy_queries` -- R+ / R- / far-empty occupancy queries (``queries.py``).
* :func:`height_map`, :func:`radar_mask` -- BEV targets and the masked-loss mask (``maps.py``).

* :func:`rays.ray_samples` -- UnO-style free / occupied samples along LiDAR rays, for the
  ``uno_*`` baselines (``rays.py``, imported on demand as ``rolls_core.labels.rays``).
* :mod:`semantic` -- per-point LiDAR ``label`` ids (SemanticKITTI) -> the project's classes.
* :mod:`frame` -- one paired scan -> the fields of one cache frame, and its ground truth.
"""
from .maps import height_map, radar_mask
from .queries import QueryConfig, occupancy_queries

__all__ = ["QueryConfig", "height_map", "occupancy_queries", "radar_mask"]
