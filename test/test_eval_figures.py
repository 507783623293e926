"""Report figures: image reductions by hand, PNGs written atomically."""
import numpy as np
import pytest

from rolls_core.errors import RollsError
from rolls_core.eval import figures
from rolls_core.eval.figures import PanelRow, bev_image, panel_figure, side_image
from rolls_core.grid import GridSpec

GRID = GridSpec(x_range=(0, 8.0), y_range=(-4.0, 4.0), z_range=(-1.2, 1.2), voxel_size=0.4)  # 20 x 20 x 6


def test_bev_and_side_images_take_the_max_over_the_band():
    occ = np.zeros(GRID.shape, np.float32)
    occ[3, 4, 0] = 0.9  # centre z = -1.0 (ground layer)
    occ[3, 4, 4] = 0.6  # centre z = 0.6
    occ[5, 10, 2] = 0.3  # centre y = 0.2, z = -0.2
    assert bev_image(occ, GRID)[3, 4] == pytest.approx(0.9)
    assert bev_image(occ, GRID, z_band=(-0.5, 1.2))[3, 4] == pytest.approx(0.6)  # above the ground layer
    side = side_image(occ, GRID, y_band=(-1.0, 1.0))
    assert side.shape == (20, 6)
    assert side[5, 2] == pytest.approx(0.3) and side[3].max() == 0.0  # y = -2.2 lies outside the band
    with pytest.raises(RollsError, match="holds no voxel centres"):
        bev_image(occ, GRID, z_band=(5.0, 6.0))


def test_panel_figure_writes_a_png_atomically(tmp_path):
    rng = np.random.default_rng(0)
    occ = np.zeros(GRID.shape, np.float32)
    occ[15:, :, :] = 0.8
    lidar = np.column_stack([np.full(200, 6.0), rng.uniform(-4, 4, 200), rng.uniform(-1.2, 1.2, 200)])
    radar = lidar[:10] + rng.normal(0, 0.2, (10, 3))
    rows = [PanelRow("stage2 / clear", radar, lidar, occ), PanelRow("stage2 / fog", radar[:3], lidar[:50], occ * 0.5)]
    out = panel_figure(tmp_path / "figs" / "panel.png", rows, GRID)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in out.parent.iterdir()] == ["panel.png"]  # no temporary left behind
    with pytest.raises(RollsError, match="shape"):
        panel_figure(tmp_path / "bad.png", [PanelRow("x", radar, lidar, occ[:5])], GRID)
    with pytest.raises(RollsError, match="no rows"):
        panel_figure(tmp_path / "none.png", [], GRID)


def test_failed_save_leaves_nothing(tmp_path, monkeypatch):
    import matplotlib.figure

    def boom(self, *a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", boom)
    fig = figures.plt.figure()
    with pytest.raises(OSError, match="disk full"):
        figures.save_figure(fig, tmp_path / "x.png")
    assert list(tmp_path.iterdir()) == []


def test_outcome_image_colours_each_observed_cell_by_hand(tmp_path):
    from rolls_core.eval.figures import (HIDDEN_FREE, OUTCOMES, SHADOWED, PublishedGridRow, outcome_image,
                                         published_grid_figure)

    grid = GridSpec(x_range=(0, 2.0), y_range=(0, 2.0), z_range=(0, 0.4), voxel_size=0.4)  # 5 x 5 cells
    g = np.full((5, 5), 10, np.int8)
    g[0, 0], g[0, 1], g[0, 2], g[0, 3], g[0, 4] = 90, 10, 40, -1, 10  # obstacles: hit, free, undecided, shadow, hidden
    g[1, 0], g[1, 1], g[1, 2], g[1, 3] = 90, 10, 40, -1  # free cells: the same outcomes
    obst = np.zeros((5, 5), bool)
    obst[0, :] = True
    free = np.zeros((5, 5), bool)
    free[1, :4] = True
    sight = obst.copy()
    sight[0, 4] = False
    row = PublishedGridRow("by hand", g, obst, free, sight)
    img = outcome_image(row)
    colour = dict(OUTCOMES)
    want = {(0, 0): "obstacle published occupied", (0, 1): "obstacle published free", (0, 2): "obstacle undecided",
            (1, 0): "free published occupied", (1, 1): "free published free", (1, 2): "free undecided"}
    for cell, name in want.items():
        assert tuple(img[cell]) == pytest.approx(colour[name]), name
    assert tuple(img[0, 3]) == pytest.approx(SHADOWED[1]) and tuple(img[1, 3]) == pytest.approx(SHADOWED[1])
    assert tuple(img[0, 4]) == pytest.approx(HIDDEN_FREE[1])
    assert (img[2:] == 0).all() and (img[1, 4] == 0).all()  # unobserved: black
    no_sight = outcome_image(PublishedGridRow("by hand", g, obst, free))
    assert tuple(no_sight[0, 4]) == pytest.approx(colour["obstacle published free"])
    out = published_grid_figure(tmp_path / "grid.png", [row], grid)
    assert out.is_file() and out.stat().st_size > 1000
