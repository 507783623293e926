"""Figures for evaluation reports: BEV images, side slices and per-method panels (matplotlib, Agg).

Views (grid frame, REP 103): the BEV shows x forward as up and y left as left, like a map seen
from above with the sensor at the bottom; the side slice shows x to the right and z up. Images
are drawn in metric extents taken from the :class:`~rolls_core.grid.GridSpec`, so point
overlays land on their voxels. Every figure is written to a temporary file in the target
folder and renamed, so a report never holds a half-written PNG.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the backend)
import numpy as np  # noqa: E402

from ..errors import RollsError  # noqa: E402
from ..grid import GridSpec  # noqa: E402
from ..atomic import atomic_file  # noqa: E402

OCC_CMAP = "viridis"


def _band(grid: GridSpec, axis: int, band) -> slice:
    """Voxel index slice along ``axis`` whose centres lie in the metric ``band = (lo, hi)``."""
    if band is None:
        return slice(None)
    c = grid.axis_centers(axis)
    sel = np.flatnonzero((c >= band[0]) & (c < band[1]))
    if sel.size == 0:
        raise RollsError(f"figure: band {tuple(band)} holds no voxel centres along axis {'xyz'[axis]}")
    return slice(int(sel[0]), int(sel[-1]) + 1)


def _check_grid_array(occupancy, grid: GridSpec) -> np.ndarray:
    occ = np.asarray(occupancy, dtype=np.float32)
    if occ.shape != grid.shape:
        raise RollsError(f"figure: occupancy must have the grid's shape {grid.shape}, got {occ.shape}")
    return occ


def bev_image(occupancy, grid: GridSpec, z_band=None) -> np.ndarray:
    """``[X, Y]`` float32 maximum of ``occupancy [X, Y, Z]`` over the voxels whose centre z lies
    in ``z_band = (z_lo, z_hi)`` (m, grid frame; default all)."""
    occ = _check_grid_array(occupancy, grid)
    return occ[:, :, _band(grid, 2, z_band)].max(axis=2)


def side_image(occupancy, grid: GridSpec, y_band=(-2.0, 2.0)) -> np.ndarray:
    """``[X, Z]`` float32 maximum of ``occupancy`` over the voxels whose centre y lies in
    ``y_band`` (m; default the 4 m corridor ahead of the sensor)."""
    occ = _check_grid_array(occupancy, grid)
    return occ[:, _band(grid, 1, y_band), :].max(axis=1)


def plot_bev(ax, image, grid: GridSpec, points=None, title: str = "", point_color: str = "r",
             point_size: float = 0.5, vmax: float = 1.0):
    """Draw a BEV ``image [X, Y]`` (or None for points only) on ``ax`` with optional
    ``points [N, >=2]`` (grid frame, m) on top. Returns the image artist (None without image)."""
    (x0, x1), (y0, y1) = grid.x_range, grid.y_range
    if image is not None:
        img = np.asarray(image)
        if img.shape != grid.bev_shape:
            raise RollsError(f"figure: BEV image must have shape {grid.bev_shape}, got {img.shape}")
        # Rows are x (up), columns y; extent left=+y so the image reads like a map.
        artist = ax.imshow(img, origin="lower", extent=(y0, y1, x0, x1), cmap=OCC_CMAP, vmin=0.0, vmax=vmax,
                           interpolation="nearest", aspect="equal")
    else:
        artist = None
        ax.set_facecolor("black")
    if points is not None and len(points):
        p = np.asarray(points)
        ax.scatter(p[:, 1], p[:, 0], s=point_size, c=point_color, linewidths=0)
    ax.set_xlim(y1, y0)
    ax.set_ylim(x0, x1)
    ax.set_xlabel("y (m)")
    ax.set_ylabel("x (m)")
    ax.set_title(title, fontsize=9)
    return artist


def plot_side(ax, image, grid: GridSpec, points=None, title: str = "", point_color: str = "r",
              point_size: float = 0.5):
    """Draw a side slice ``image [X, Z]`` (x right, z up) with optional ``points [N, 3]``;
    returns the image artist."""
    img = np.asarray(image)
    if img.shape != (grid.shape[0], grid.shape[2]):
        raise RollsError(f"figure: side image must have shape {(grid.shape[0], grid.shape[2])}, got {img.shape}")
    (x0, x1), (z0, z1) = grid.x_range, grid.z_range
    artist = ax.imshow(img.T, origin="lower", extent=(x0, x1, z0, z1), cmap=OCC_CMAP, vmin=0.0, vmax=1.0,
                       interpolation="nearest", aspect="auto")
    if points is not None and len(points):
        p = np.asarray(points)
        ax.scatter(p[:, 0], p[:, 2], s=point_size, c=point_color, linewidths=0)
    ax.set_xlim(x0, x1)
    ax.set_ylim(z0, z1)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_title(title, fontsize=9)
    return artist


@dataclass
class PanelRow:
    """One row of :func:`panel_figure`: a method on one frame.

    Attributes:
        title: row label, e.g. ``"rolls_stage2 / urban fog"``.
        radar_points: ``[N, >=3]`` radar input, grid frame (m).
        lidar_points: ``[M, >=3]`` LiDAR ground truth (the clean scan), grid frame (m).
        occupancy: ``[X, Y, Z]`` predicted occupancy probabilities.
        input_label: title of the first column (e.g. ``"LiDAR input (fog)"`` when
            ``radar_points`` holds a LiDAR-input method's scan instead).
    """

    title: str
    radar_points: np.ndarray
    lidar_points: np.ndarray
    occupancy: np.ndarray
    input_label: str = "radar input"


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """Save ``fig`` as PNG to ``path`` through a temporary file and an atomic rename; closes it."""
    try:
        with atomic_file(path, "wb") as f:
            fig.savefig(f, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    return Path(path)


def panel_figure(path: str | Path, rows: list[PanelRow], grid: GridSpec, z_band=None, y_band=(-2.0, 2.0),
                 threshold: float = 0.5, dpi: int = 110) -> Path:
    """Write a PNG with one row per :class:`PanelRow` and four columns: radar input (BEV points),
    LiDAR ground truth (BEV points), predicted occupancy BEV (max over ``z_band``) with the
    LiDAR points, and the side slice (x-z, max over ``y_band``) with the LiDAR points in it.

    Put rows of the same method in clear and fog next to each other to compare conditions.
    Occupancy is drawn as probabilities on a fixed 0..1 colour scale (one colour bar per row),
    so rows and figures compare; LiDAR points are red on the occupancy views.
    """
    if not rows:
        raise RollsError("panel_figure: no rows to draw")
    fig, axes = plt.subplots(len(rows), 4, figsize=(16, 4.2 * len(rows)), squeeze=False,
                             gridspec_kw={"width_ratios": [1, 1, 1, 1.6]})
    for r, row in enumerate(rows):
        radar = np.asarray(row.radar_points)
        lidar = np.asarray(row.lidar_points)
        occ = _check_grid_array(row.occupancy, grid)
        ax = axes[r]
        plot_bev(ax[0], None, grid, radar, f"{row.title}\n{row.input_label} ({len(radar)} pts)", "w",
                 3.0 if len(radar) < 20000 else 0.3)
        plot_bev(ax[1], None, grid, lidar, f"LiDAR ground truth ({len(lidar)} pts)", "w", 0.3)
        plot_bev(ax[2], bev_image(occ, grid, z_band), grid, lidar, "predicted occupancy (BEV max)", "r", 0.1)
        in_band = lidar[(lidar[:, 1] >= y_band[0]) & (lidar[:, 1] < y_band[1])] if len(lidar) else lidar
        im = plot_side(ax[3], side_image(occ, grid, y_band), grid, in_band,
                       f"side slice y in [{y_band[0]:g}, {y_band[1]:g}) m; "
                       f"{int((occ >= threshold).sum())} voxels >= {threshold:g}", "r", 1.0)
        fig.colorbar(im, ax=ax[3], fraction=0.04, pad=0.02, label="occupancy")
    fig.tight_layout()
    return save_figure(fig, path, dpi)


@dataclass
class PublishedGridRow:
    """One row of :func:`published_grid_figure`: a method's published grid on one frame.

    Attributes:
        title: row label, e.g. ``"rolls_stage1 / urban_clear (scan 12)"``.
        obstacle_grid: ``[X, Y]`` int8 published grid (0..100, -1 unknown).
        truth_obstacle, truth_free: ``[X, Y]`` bool observed obstacle / free cells.
        truth_in_sight: ``[X, Y]`` bool obstacle cells in the radar's line of sight, or None
            (:func:`rolls_core.eval.navigation.radar_line_of_sight`).
    """

    title: str
    obstacle_grid: np.ndarray
    truth_obstacle: np.ndarray
    truth_free: np.ndarray
    truth_in_sight: np.ndarray | None = None


# outcome colours of the published grid against the observed truth
OUTCOMES = (("obstacle published occupied", (1.0, 1.0, 1.0)), ("obstacle published free", (1.0, 0.1, 0.1)),
            ("obstacle undecided", (1.0, 0.6, 0.0)), ("free published occupied", (0.3, 0.5, 1.0)),
            ("free published free", (0.1, 0.55, 0.2)), ("free undecided", (0.5, 0.5, 0.5)))
# an obstacle published free that the radar could not see (out of its line of sight)
HIDDEN_FREE = ("obstacle out of the radar's sight, published free", (0.55, 0.1, 0.55))
# an observed cell published unknown: in the field of view, behind a published obstacle
SHADOWED = ("observed cell published unknown (shadow)", (0.0, 0.75, 0.75))


def outcome_image(row: PublishedGridRow) -> np.ndarray:
    """``[X, Y, 3]`` float32 RGB of each observed cell's outcome at Nav2's thresholds (the colours of
    :data:`OUTCOMES`; :data:`HIDDEN_FREE` over an obstacle published free out of the radar's sight
    when the row gives ``truth_in_sight``; :data:`SHADOWED` over an observed cell published -1),
    unobserved cells black."""
    from .navigation import NAV2_FREE, NAV2_OCCUPIED

    g = np.asarray(row.obstacle_grid)
    pub_occ, pub_free = g >= NAV2_OCCUPIED, (g >= 0) & (g < NAV2_FREE)
    undecided = ~pub_occ & ~pub_free
    obst, free = np.asarray(row.truth_obstacle, bool), np.asarray(row.truth_free, bool)
    out = np.zeros((*g.shape, 3), np.float32)
    for (_, colour), mask in zip(OUTCOMES, (obst & pub_occ, obst & pub_free, obst & undecided, free & pub_occ,
                                            free & pub_free, free & undecided)):
        out[mask] = colour
    out[(obst | free) & (g < 0)] = SHADOWED[1]
    if row.truth_in_sight is not None:
        out[obst & pub_free & ~np.asarray(row.truth_in_sight, bool)] = HIDDEN_FREE[1]
    return out


def published_grid_figure(path: str | Path, rows: list[PublishedGridRow], grid: GridSpec, dpi: int = 110) -> Path:
    """Write a PNG with one row per :class:`PublishedGridRow` and two columns: the published grid
    (0..100 grey scale, unknown -1 dark blue) with the observed obstacle cells outlined in red
    dots, and each observed cell coloured by its outcome at Nav2's thresholds (:data:`OUTCOMES`:
    red = an observed obstacle published free; purple, :data:`HIDDEN_FREE`, where the row gives
    ``truth_in_sight``: one published free that the radar could not see; teal, :data:`SHADOWED`:
    one published unknown, behind a published obstacle), unobserved black."""
    from matplotlib.patches import Patch

    from .navigation import NAV2_FREE

    if not rows:
        raise RollsError("published_grid_figure: no rows to draw")
    fig, axes = plt.subplots(len(rows), 2, figsize=(11, 4.6 * len(rows)), squeeze=False)
    (x0, x1), (y0, y1) = grid.x_range, grid.y_range
    for r, row in enumerate(rows):
        g = np.asarray(row.obstacle_grid)
        if g.shape != grid.bev_shape:
            raise RollsError(f"figure: published grid must have shape {grid.bev_shape}, got {g.shape}")
        img = np.zeros((*grid.bev_shape, 3), np.float32)
        img[:] = (g.clip(0, 100) / 100.0)[..., None]
        img[g < 0] = (0.05, 0.05, 0.3)
        ax = axes[r]
        ax[0].imshow(img, origin="lower", extent=(y0, y1, x0, x1), interpolation="nearest", aspect="equal")
        i, j = np.nonzero(row.truth_obstacle)
        c = grid.cell_to_center(np.stack([i, j], axis=1)) if i.size else np.zeros((0, 2))
        ax[0].scatter(c[:, 1], c[:, 0], s=1.5, c="r", linewidths=0)
        ax[0].set_title(f"{row.title}\npublished grid (white 100, black 0, blue unknown; red: observed obstacle)",
                        fontsize=9)
        out = outcome_image(row)
        pub_free = (g >= 0) & (g < NAV2_FREE)
        n_obst = int(row.truth_obstacle.sum())
        n_bad = int((row.truth_obstacle & pub_free).sum())
        title = f"against the observed truth: {n_bad} of {n_obst} obstacle cells published free"
        if row.truth_in_sight is not None:
            hidden = row.truth_obstacle & pub_free & ~np.asarray(row.truth_in_sight, bool)
            title += f",\n{int(hidden.sum())} of them out of the radar's sight (purple)"
        n_shadow = int(((row.truth_obstacle | row.truth_free) & (g < 0)).sum())
        if n_shadow:
            title += f"; {n_shadow} observed cells in the shadow (teal)"
        ax[1].imshow(out, origin="lower", extent=(y0, y1, x0, x1), interpolation="nearest", aspect="equal")
        ax[1].set_title(title, fontsize=9)
        for a in ax:
            a.set_xlim(y1, y0)
            a.set_ylim(x0, x1)
            a.set_xlabel("y (m)")
            a.set_ylabel("x (m)")
        if r == 0:
            shown = OUTCOMES + ((HIDDEN_FREE,) if any(x.truth_in_sight is not None for x in rows) else ()) \
                + ((SHADOWED,) if any(((x.truth_obstacle | x.truth_free) & (np.asarray(x.obstacle_grid) < 0)).any()
                                      for x in rows) else ())
            ax[1].legend(handles=[Patch(color=c, label=n) for n, c in shown], fontsize=7, loc="upper right",
                         framealpha=0.8, facecolor="black", labelcolor="white")
    fig.tight_layout()
    return save_figure(fig, path, dpi)
