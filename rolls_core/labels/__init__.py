"""LiDAR pseudo labels (DESIGN.md section 5): pure functions of (points, sensor origin, rng).

* :func:`occupancy_queries` -- R+ / R- / far-empty occupancy queries (``queries.py``).
* :func:`height_map`, :func:`radar_mask` -- BEV targets and the masked-loss mask (``maps.py``).

UnO-style ray samples (for the ``uno_*`` baselines) belong in a sibling ``rays.py`` with the
same signature style ``(points, origin, rng, cfg) -> arrays``; not built yet.
"""
from .maps import height_map, inside_grid, radar_mask
from .queries import QueryConfig, occupancy_queries

__all__ = ["QueryConfig", "height_map", "inside_grid", "occupancy_queries", "radar_mask"]
