"""Bird's-eye-view preview: radar, LiDAR and ground truth side by side (matplotlib, Agg)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..atomic import atomic_path
from ..errors import RollsError
from ..grid import GridSpec
from .world import LABEL_NAMES

# label -> colour (unlabeled, ground, building, vehicle, pedestrian, vegetation, pole)
LABEL_COLORS = np.array([[0.5, 0.5, 0.5], [0.75, 0.7, 0.6], [0.35, 0.45, 0.75], [0.9, 0.2, 0.2],
                         [1.0, 0.6, 0.0], [0.2, 0.65, 0.25], [0.6, 0.2, 0.7]])


def draw_preview(path: Path, lidar: np.ndarray, radar_xyz: np.ndarray, radar: np.ndarray, gt: np.ndarray,
                 grid: GridSpec, title: str) -> Path:
    """Write a PNG with three BEV panels in the grid frame: radar points coloured by
    Doppler, LiDAR points (with weather, moved into the grid frame) coloured by height, ground-truth
    occupied voxels coloured by class. ``radar_xyz [N, 3]`` is the radar scan moved into the grid frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    path = Path(path)
    if not path.parent.exists():
        raise RollsError(f"{path}: parent directory does not exist")
    (x0, x1), (y0, y1) = grid.x_range, grid.y_range
    fig, axes = plt.subplots(1, 3, figsize=(18, 6.4), constrained_layout=True)
    ax = axes[0]
    sc = ax.scatter(radar_xyz[:, 1], radar_xyz[:, 0], c=radar["doppler"], s=4, cmap="coolwarm", vmin=-12, vmax=12)
    fig.colorbar(sc, ax=ax, label="Doppler (m/s)", shrink=0.8)
    ax.set_title(f"4D radar ({len(radar)} points)")
    ax = axes[1]
    sc = ax.scatter(lidar["y"], lidar["x"], c=lidar["z"], s=0.3, cmap="viridis", vmin=grid.z_range[0],
                    vmax=grid.z_range[1])
    fig.colorbar(sc, ax=ax, label="z (m)", shrink=0.8)
    ax.set_title(f"LiDAR with weather ({len(lidar)} points)")
    ax = axes[2]
    order = np.argsort(gt["z"])  # highest voxel on top
    ax.scatter(gt["y"][order], gt["x"][order], c=LABEL_COLORS[gt["label"][order]], s=2, marker="s", linewidths=0)
    ax.legend(handles=[Patch(color=LABEL_COLORS[i], label=LABEL_NAMES[i]) for i in range(1, 7)], loc="upper left",
              fontsize=7)
    ax.set_title(f"ground-truth occupancy ({len(gt)} voxels)")
    for ax in axes:
        ax.set_xlim(y1, y0)  # y left: looking down with x up the page
        ax.set_ylim(x0 - 2, x1)
        ax.set_aspect("equal")
        ax.set_xlabel("y (m)")
        ax.set_ylabel("x (m)")
        ax.plot([0], [0], "k^", ms=8)
    fig.suptitle(title)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return path
