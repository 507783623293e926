"""Rendered depth from an occupancy grid along LiDAR rays (DESIGN.md section 6, UnO / 4D-Occ).

For every evaluation LiDAR point ``p`` that lies in the grid, the ray from the LiDAR origin
``o`` through ``p`` (unit direction ``u``) is marched from where it enters the grid to where it
leaves it. The rendered depth ``d^`` is the distance from ``o`` to the first point on the ray
where the trilinearly interpolated occupancy is ``>= threshold`` (0.5), clamped at the ray's
exit from the grid; the measured depth ``d = |p - o|`` is clamped to the same interval.

Trilinear convention: the value ``occupancy[i, j, k]`` sits at the voxel centre
``grid.index_to_center((i, j, k))``. Between centres the value is interpolated trilinearly;
within half a voxel of the grid boundary (outside the outermost centres) the nearest centre's
value is held (border replicate, ``grid_sample(padding_mode="border", align_corners=False)``).

Marching: samples at ``t = t_enter + n * step`` (``step <= min voxel / 2``, n = 0, 1, ...)
and finally ``t_exit`` itself; at the first sample ``>= threshold`` the crossing is refined by
bisection between it and the previous sample (``BISECT_ITERS`` halvings, i.e. to within
``step / 2**11``). A hit at the very first sample (occupied at the grid entry) gives ``t_enter``.

Empty space is skipped without changing the result. A point's value is a convex combination of
the 8 centres around it (its "dual cell"), so only cells with a corner ``>= threshold`` can
reach it. From a cell at chessboard distance ``D >= 2`` (in cells) to the nearest such cell,
every point closer than ``(D - 1) * min voxel`` is provably below the threshold, so the lattice
samples in that range are jumped over (sphere tracing on the sample lattice).
``skip_empty=False`` evaluates every sample and gives identical depths (a tested property).

All arrays are in the grid frame, metres. Rays are processed in chunks of ``chunk_rays`` so
memory stays bounded; per-ray state is O(1), about 200 bytes per ray of a chunk.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..errors import RollsError
from ..grid import GridSpec

DEFAULT_THRESHOLD = 0.5
BISECT_ITERS = 10
DEFAULT_CHUNK_RAYS = 262_144


@dataclass
class RenderedRays:
    """Per-ray result of :func:`render_depth`; M = ``ray_mask.sum()`` rays.

    Attributes:
        origin: ``[3]`` float64 LiDAR origin, grid frame.
        ray_mask: ``[N]`` bool, the input points whose ray counts (point in the grid and not
            at the origin).
        directions: ``[M, 3]`` float64 unit ray directions.
        rendered_depth: ``[M]`` float64 ``d^`` (m) from the origin.
        measured_depth: ``[M]`` float64 ``d`` (m), clamped to ``[entry_depth, exit_depth]``.
        entry_depth, exit_depth: ``[M]`` float64 distances where the ray enters / leaves the grid.
        hit: ``[M]`` bool, a threshold crossing was found before the exit (else ``d^`` is the exit).
    """

    origin: np.ndarray
    ray_mask: np.ndarray
    directions: np.ndarray
    rendered_depth: np.ndarray
    measured_depth: np.ndarray
    entry_depth: np.ndarray
    exit_depth: np.ndarray
    hit: np.ndarray

    def __len__(self) -> int:
        return int(self.rendered_depth.shape[0])

    def rendered_points(self) -> np.ndarray:
        """``[M, 3]`` float64 ``o + d^ u``: the point cloud the occupancy renders."""
        return self.origin + self.rendered_depth[:, None] * self.directions

    def measured_points(self) -> np.ndarray:
        """``[M, 3]`` float64 ``o + d u``: the measured in-grid points (clamped like ``d^``)."""
        return self.origin + self.measured_depth[:, None] * self.directions


def _check_occupancy(occupancy, grid: GridSpec) -> np.ndarray:
    occ = np.asarray(occupancy.detach().cpu() if hasattr(occupancy, "detach") else occupancy)
    if occ.shape != grid.shape:
        raise RollsError(f"occupancy: expected shape {grid.shape} (grid X, Y, Z), got {occ.shape}")
    if not np.issubdtype(occ.dtype, np.number) and occ.dtype != bool:
        raise RollsError(f"occupancy: expected numbers, got dtype {occ.dtype}")
    occ = np.ascontiguousarray(occ, dtype=np.float32)
    if not np.isfinite(occ).all():
        raise RollsError("occupancy: contains NaN or infinite values")
    return occ


def _check_points(points, name: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 3:
        raise RollsError(f"{name}: expected [N, >=3] points, got shape {p.shape}")
    return p[:, :3]


class _Lattice:
    """The occupancy in the form the hot loop uses.

    ``padded`` is the grid with a one-voxel border that replicates the edge values, flattened:
    in padded index units ``u = (x - x_min) / vx + 0.5`` a point lies in the dual cell
    ``floor(u)`` whose 8 corners ``floor(u) + {0, 1}`` are the centres it interpolates, so
    trilinear interpolation needs no bounds checks and the border value is held outside the
    outermost centres.
    """

    def __init__(self, occ: np.ndarray, grid: GridSpec):
        self.lower = grid.lower
        self.inv_voxel = 1.0 / grid.voxel
        padded = np.pad(occ, 1, mode="edge")
        self.padded_shape = padded.shape
        self.flat = padded.ravel()
        sy, sz = padded.shape[1] * padded.shape[2], padded.shape[2]
        self.strides = (sy, sz, 1)
        self.corners = [dx * sy + dy * sz + dz for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)]
        # Cell n (last centre to the padded border) is constant, so clipping into it is exact.
        self.u_max = [float(n) + 0.5 for n in grid.shape]

    def to_units(self, x, y, z) -> list[np.ndarray]:
        """Points in padded index units ``u = (x - lower) / voxel + 0.5`` (see class docstring)."""
        return [(c - self.lower[a]) * self.inv_voxel[a] + 0.5 for a, c in enumerate((x, y, z))]

    def cell_and_weights(self, us):
        """Flat dual-cell index ``[N]`` and fractional offsets ``(wx, wy, wz)`` of points given in
        padded index units (``us`` is overwritten)."""
        base = 0
        ws = []
        for a, u in enumerate(us):
            np.clip(u, 0.0, self.u_max[a], out=u)
            i = u.astype(np.int32)  # u >= 0, so truncation is floor
            ws.append(u - i)
            base = base + i * self.strides[a]
        return base, ws

    def interpolate(self, base, ws) -> np.ndarray:
        """Trilinear value in the cells ``base`` at offsets ``ws`` (from :meth:`cell_and_weights`)."""
        return _blend([self.flat[base + off] for off in self.corners], ws)

    def corner_values(self, cells: np.ndarray) -> np.ndarray:
        """``[8, len(cells)]`` float32 corner values of dual cells, rows ordered ``4 dx + 2 dy + dz``."""
        return self.flat[np.asarray(self.corners)[:, None] + cells[None, :]]

    def trilinear(self, x, y, z) -> np.ndarray:
        """Occupancy at points given as coordinate arrays (module docstring convention)."""
        return self.interpolate(*self.cell_and_weights(self.to_units(x, y, z)))

    def candidate_distance(self, threshold: float) -> np.ndarray | None:
        """Flat (padded layout) chessboard distance, in cells, from each dual cell to the nearest
        dual cell with a corner ``>= threshold`` (0 there), or None if there is none.

        A point's value is a convex combination of its cell's 8 corners, so only those cells
        can reach the threshold.
        """
        above = self.flat.reshape(self.padded_shape) >= threshold
        if not above.any():
            return None
        # Cell c has corners c..c+1: a 2x2x2 maximum anchored at c (the last slab is unused).
        cell = ndimage.maximum_filter(above, size=2, origin=-1, mode="nearest")
        return ndimage.distance_transform_cdt(~cell, metric="chessboard").astype(np.int32).ravel()


def _blend(c, ws) -> np.ndarray:
    """Trilinear blend of the 8 corner values ``c[4 dx + 2 dy + dz]`` at offsets ``(wx, wy, wz)``."""
    wx, wy, wz = ws
    c00 = c[0] + (c[1] - c[0]) * wz
    c01 = c[2] + (c[3] - c[2]) * wz
    c10 = c[4] + (c[5] - c[4]) * wz
    c11 = c[6] + (c[7] - c[6]) * wz
    c0 = c00 + (c01 - c00) * wy
    c1 = c10 + (c11 - c10) * wy
    return c0 + (c1 - c0) * wx


def trilinear(occupancy, grid: GridSpec, points) -> np.ndarray:
    """``[N]`` float64 trilinear occupancy at ``points [N, >=3]`` (grid frame, m).

    Values sit at voxel centres; outside the outermost centres the border value is held.
    """
    lat = _Lattice(_check_occupancy(occupancy, grid), grid)
    p = _check_points(points, "points")
    return np.asarray(lat.trilinear(p[:, 0], p[:, 1], p[:, 2]), dtype=np.float64)


def ray_box_intersection(origin, directions, lower, upper) -> tuple[np.ndarray, np.ndarray]:
    """Slab test of rays ``origin [3] + t * directions [N, 3]`` (t >= 0) against the closed box
    ``[lower, upper]``. Returns ``(t_enter [N], t_exit [N])`` float64; a ray that misses has
    ``t_enter > t_exit``. Rays starting inside have ``t_enter = 0``."""
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    t_enter = np.zeros(d.shape[0])
    t_exit = np.full(d.shape[0], np.inf)
    for a in range(3):
        da = d[:, a]
        par = da == 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lower[a] - o[a]) / da
            t2 = (upper[a] - o[a]) / da
        tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
        # A ray parallel to this slab is inside it everywhere or nowhere.
        inside = lower[a] <= o[a] <= upper[a]
        tmin[par] = -np.inf if inside else np.inf
        tmax[par] = np.inf if inside else -np.inf
        np.maximum(t_enter, tmin, out=t_enter)
        np.minimum(t_exit, tmax, out=t_exit)
    return t_enter, t_exit


def _march(lat: _Lattice, dist: np.ndarray | None, vmin: float, threshold: float, origin: np.ndarray,
           dirs: np.ndarray, t_start: np.ndarray, t_end: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """First lattice sample ``t_start + min(n*step, t_end - t_start)`` at or above the threshold,
    refined by bisection. Returns ``(depth [R], hit [R])``; rays without a crossing get ``t_end``."""
    R = t_start.shape[0]
    depth = t_end.copy()
    hit = np.zeros(R, dtype=bool)
    hit_n = np.zeros(R, dtype=np.int32)
    last_n = np.ceil((t_end - t_start) / step).astype(np.int32)
    # Per-ray state, compacted as rays finish: id, start and per-step increment in padded index
    # units (float32: 4 um at 50 m, far below the 0.2 mm margin of the jump table), lattice index.
    ids = np.arange(R)
    start_u = [u.astype(np.float32) for u in lat.to_units(*(origin[a] + t_start * dirs[:, a] for a in range(3)))]
    inc_u = [(dirs[:, a] * step * lat.inv_voxel[a]).astype(np.float32) for a in range(3)]
    exit_u = [u.astype(np.float32) for u in lat.to_units(*(origin[a] + t_end * dirs[:, a] for a in range(3)))]
    state = [ids, last_n, *start_u, *inc_u, *exit_u]
    n = np.zeros(R, dtype=np.int32)
    live = np.ones(R, dtype=bool)
    if dist is not None:
        # Samples to jump from a cell at chessboard distance D: the skipped ones lie closer than
        # (D - 1) voxels, less a 0.2 mm float margin (see module docstring); index 0 is unused.
        x = (np.arange(int(dist.max()) + 1) - 1) * (vmin / step) - 1e-3
        jump = np.maximum(np.ceil(x), 1).astype(np.int32)
        # Corner values of the candidate cells, gathered in one go per sample.
        cand_cells = np.flatnonzero(dist == 0)
        # The last slab of each axis is never a point's cell (its corners would lie outside).
        idx = np.unravel_index(cand_cells, lat.padded_shape)
        cand_cells = cand_cells[np.all([i < s - 1 for i, s in zip(idx, lat.padded_shape)], axis=0)]
        cand_row = np.full(dist.shape, -1, dtype=np.int32)
        cand_row[cand_cells] = np.arange(cand_cells.size, dtype=np.int32)
        cand_corners = lat.corner_values(cand_cells)
    while n.size:
        ids, last_n, sx, sy, sz, ix, iy, iz, ex, ey, ez = state
        nf = n.astype(np.float32)
        us = [sx + nf * ix, sy + nf * iy, sz + nf * iz]
        at_exit = n == last_n  # the last sample is the exit point itself
        if at_exit.any():
            for u, e in zip(us, (ex, ey, ez)):
                u[at_exit] = e[at_exit]
        base, ws = lat.cell_and_weights(us)
        if dist is None:
            above = lat.interpolate(base, ws) >= threshold
            advance = 1
        else:
            D = dist[base]
            cand = np.flatnonzero(D == 0)
            above = np.zeros(n.size, dtype=bool)
            if cand.size:
                corners = cand_corners[:, cand_row[base[cand]]]
                above[cand] = _blend(corners, [w[cand] for w in ws]) >= threshold
            advance = jump[D]
        above &= live
        if above.any():
            rays = ids[above]
            depth[rays] = np.minimum(t_start[rays] + n[above] * step, t_end[rays])
            hit[rays] = True
            hit_n[rays] = n[above]
        live &= ~above & ~at_exit
        n = np.minimum(n + advance, last_n)
        # Compact only once a fifth of the rays finished: copying the state costs about as
        # much as one more sample of the finished rays.
        n_live = int(np.count_nonzero(live))
        if n_live < 0.8 * live.size:
            n = n[live]
            state = [c[live] for c in state]
            live = np.ones(n_live, dtype=bool)
    # Bisection between the previous lattice sample (below the threshold, or provably so) and
    # the first one at or above it; a hit at the first sample (n = 0) is exact.
    ref = np.flatnonzero(hit & (hit_n > 0))
    hi = depth[ref]
    lo = t_start[ref] + (hit_n[ref] - 1) * step
    d_ref = [dirs[ref, a] for a in range(3)]
    for _ in range(BISECT_ITERS):
        mid = 0.5 * (lo + hi)
        up = lat.trilinear(*(origin[a] + mid * d_ref[a] for a in range(3))) >= threshold
        hi = np.where(up, mid, hi)
        lo = np.where(up, lo, mid)
    depth[ref] = 0.5 * (lo + hi)
    return depth, hit


def render_depth(occupancy, grid: GridSpec, origin, points, threshold: float = DEFAULT_THRESHOLD,
                 step: float | None = None, skip_empty: bool = True,
                 chunk_rays: int = DEFAULT_CHUNK_RAYS) -> RenderedRays:
    """Render depth along the rays from ``origin`` through ``points``.

    Args:
        occupancy: ``[X, Y, Z]`` occupancy probabilities on ``grid`` (numpy or CPU torch).
        grid: the grid the occupancy lives on.
        origin: ``[3]`` LiDAR origin in the grid frame (m); may lie outside the grid.
        points: ``[N, >=3]`` evaluation LiDAR points, grid frame (m); only xyz is used.
        threshold: occupancy level of a surface (0.5 in the protocol).
        step: marching step (m), at most half the smallest voxel edge; default exactly that.
        skip_empty: jump over provably empty space (same result, faster).
        chunk_rays: rays processed at once (bounds memory).

    Returns:
        :class:`RenderedRays` for the points that lie in the grid and not at the origin.
    """
    occ = _check_occupancy(occupancy, grid)
    pts = _check_points(points, "points")
    o = np.asarray(origin, dtype=np.float64).reshape(-1)
    if o.shape != (3,) or not np.isfinite(o).all():
        raise RollsError(f"origin: expected 3 finite numbers, got {origin!r}")
    vmin = float(grid.voxel.min())
    step = vmin / 2.0 if step is None else float(step)
    if not (0.0 < step <= vmin / 2.0 + 1e-12):
        raise RollsError(f"step: must be in (0, {vmin / 2:g}] m (half the smallest voxel), got {step!r}")
    if not 0.0 < threshold <= 1.0:
        raise RollsError(f"threshold: must be in (0, 1], got {threshold!r}")
    if chunk_rays < 1:
        raise RollsError(f"chunk_rays: must be positive, got {chunk_rays!r}")

    offset = pts - o
    rng = np.linalg.norm(offset, axis=1)
    mask = grid.in_bounds(pts) & (rng > 0.0) & np.isfinite(rng)
    dirs = offset[mask] / rng[mask, None]
    rng = rng[mask]
    t_enter, t_exit = ray_box_intersection(o, dirs, grid.lower, grid.upper)
    # A point in the box lies on its ray's in-box segment; guard float round-off anyway.
    t_enter = np.minimum(t_enter, rng)
    t_exit = np.maximum(t_exit, rng)
    measured = np.clip(rng, t_enter, t_exit)

    lat = _Lattice(occ, grid)
    dist = lat.candidate_distance(threshold)
    depth = t_exit.copy()
    hit = np.zeros(dirs.shape[0], dtype=bool)
    if dist is not None:
        dist = dist if skip_empty else None
        for s in range(0, dirs.shape[0], chunk_rays):
            sl = slice(s, s + chunk_rays)
            depth[sl], hit[sl] = _march(lat, dist, vmin, threshold, o, dirs[sl], t_enter[sl], t_exit[sl], step)
    return RenderedRays(origin=o, ray_mask=mask, directions=dirs, rendered_depth=np.minimum(depth, t_exit),
                        measured_depth=measured, entry_depth=t_enter, exit_depth=t_exit, hit=hit)
