"""Occupancy queries from one LiDAR scan (DESIGN.md section 5, in the style of ALSO).

For a LiDAR point p seen from the sensor at c, with u = (p - c) / |p - c|:

* occupied ("R+") queries  p + r u  just behind the surface, label 1;
* near-empty ("R-") queries p - r u just in front of it, label 0;
* far-empty queries c + t (p - c), t ~ U(0, 1), uniform on the ray, label 0;

with r = d * U(0, 1] (d = ``QueryConfig.surface_offset``, 0.1 m by default). All in the
grid frame, metres. Every frame gets exactly ``QueryConfig.num_queries`` queries so batches
stack; points are drawn with replacement.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import RollsError
from ..grid import GridSpec


@dataclass
class QueryConfig:
    """How many queries of each kind, and how far from the surface.

    Attributes:
        num_queries: Q, queries per frame (all three kinds together).
        occupied_fraction: share of R+ (occupied) queries; the default 0.5 balances the BCE.
        near_empty_fraction: share of R- queries; far-empty gets the rest (0.25 by default).
        surface_offset: d in metres; r = d * U(0, 1].
        min_range: LiDAR points closer than this to the sensor (m) are ignored (ego-vehicle returns).
    """

    num_queries: int = 8192
    occupied_fraction: float = 0.5
    near_empty_fraction: float = 0.25
    surface_offset: float = 0.1
    min_range: float = 0.5

    def validate(self) -> None:
        if self.num_queries < 1:
            raise RollsError(f"queries.num_queries must be >= 1, got {self.num_queries}")
        fo, fn = self.occupied_fraction, self.near_empty_fraction
        if not (0.0 <= fo <= 1.0 and 0.0 <= fn <= 1.0 and fo + fn <= 1.0 + 1e-9):
            raise RollsError(
                f"queries: occupied_fraction {fo} and near_empty_fraction {fn} must be in [0, 1] and sum to <= 1")
        if not self.surface_offset > 0:
            raise RollsError(f"queries.surface_offset must be > 0 m, got {self.surface_offset}")
        if self.min_range < 0:
            raise RollsError(f"queries.min_range must be >= 0 m, got {self.min_range}")

    def counts(self) -> tuple[int, int, int]:
        """``(occupied, near_empty, far_empty)`` query counts summing to ``num_queries``."""
        n_occ = int(round(self.num_queries * self.occupied_fraction))
        n_near = min(int(round(self.num_queries * self.near_empty_fraction)), self.num_queries - n_occ)
        return n_occ, n_near, self.num_queries - n_occ - n_near


def _keep_in_grid(q: np.ndarray, grid: GridSpec, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rows of ``q`` inside the grid (resampled with replacement); empty when none is."""
    inside = q[grid.in_bounds(q)]
    if inside.shape[0] == 0 or n == 0:
        return inside[:0]
    if inside.shape[0] >= n:
        return inside[:n]
    return inside[rng.integers(0, inside.shape[0], size=n)]


def occupancy_queries(points: np.ndarray, origin: np.ndarray, rng: np.random.Generator,
                      cfg: QueryConfig | None = None, grid: GridSpec | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Occupancy queries and labels from one LiDAR scan. Pure: depends only on its arguments.

    Args:
        points: ``[N, >=3]`` LiDAR points, grid frame (m); only those inside ``grid`` and
            beyond ``cfg.min_range`` are used.
        origin: ``[3]`` LiDAR sensor position c, grid frame (m).
        rng: the only source of randomness.
        cfg: counts and offsets (defaults: :class:`QueryConfig`).
        grid: the grid (default :class:`GridSpec`); queries outside it are redrawn.

    Returns:
        ``queries [Q, 3]`` float32 (grid frame, m) and ``labels [Q]`` float32 (1 occupied,
        0 empty), ordered R+, R-, far-empty. ``RollsError`` when no usable point exists.
    """
    cfg = cfg or QueryConfig()
    grid = grid or GridSpec()
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise RollsError(f"occupancy_queries: points must be [N, >=3], got shape {pts.shape}")
    c = np.asarray(origin, dtype=np.float64).reshape(3)
    # Cheap filters on the whole scan first; rays are built only for the drawn points.
    use = grid.in_bounds(pts)
    d2 = np.zeros(pts.shape[0], dtype=np.float64)
    for axis in range(3):
        d2 += (pts[:, axis] - c[axis]) ** 2
    use &= d2 > max(cfg.min_range, 1e-6) ** 2
    idx = np.flatnonzero(use)
    if idx.size == 0:
        raise RollsError("occupancy_queries: no LiDAR point inside the grid beyond min_range")
    n_occ, n_near, n_far = cfg.counts()
    # Oversample so that queries pushed out of the grid can be dropped without running short.
    over = 1.25

    def draw(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(p, ray, u)`` float64 of ``ceil(1.25 n)`` points drawn with replacement."""
        p = pts[idx[rng.integers(0, idx.size, size=max(int(np.ceil(n * over)), 1))], :3].astype(np.float64)
        ray = p - c
        return p, ray, ray / np.linalg.norm(ray, axis=1, keepdims=True)

    d = cfg.surface_offset
    p, _, u = draw(n_occ)
    r = d * (1.0 - rng.random(p.shape[0]))  # (0, d]: r = 0 would put a query on the surface itself
    occ = _keep_in_grid(p + r[:, None] * u, grid, n_occ, rng)
    p, _, u = draw(n_near)
    r = d * (1.0 - rng.random(p.shape[0]))
    near = _keep_in_grid(p - r[:, None] * u, grid, n_near, rng)
    _, ray, _ = draw(n_far)
    t = rng.random(ray.shape[0])
    far = _keep_in_grid(c + t[:, None] * ray, grid, n_far, rng)
    if occ.shape[0] < n_occ:  # every R+ left the grid (points on its far faces): use the surface points
        occ = _keep_in_grid(draw(n_occ)[0], grid, n_occ, rng)
    empties = np.concatenate([near, far])
    n_empty = n_near + n_far
    if empties.shape[0] < n_empty and empties.shape[0] > 0:
        empties = np.concatenate([empties, empties[rng.integers(0, empties.shape[0], n_empty - empties.shape[0])]])
    queries = np.concatenate([occ, empties]).astype(np.float32)
    labels = np.concatenate([np.ones(occ.shape[0], np.float32), np.zeros(empties.shape[0], np.float32)])
    if queries.shape[0] != cfg.num_queries:
        raise RollsError(f"occupancy_queries: could only place {queries.shape[0]} of {cfg.num_queries} "
                         "queries inside the grid (is the sensor origin far outside it?)")
    return queries, labels
