"""raw_radar rasterization and the method registry."""
import math

import numpy as np
import pytest

from rolls_core.errors import RollsError
from rolls_core.eval.baselines import METHODS, get_method, raw_radar_occupancy
from rolls_core.eval.render import render_depth
from rolls_core.grid import GridSpec

GRID = GridSpec(z_range=(-3.0, 3.0))  # 128 x 128 x 15, z from -3 m


def test_raw_radar_marks_the_voxel_of_each_point():
    # (10.2 - 0) / 0.4 = 25.5 -> 25; (-3.0 + 25.6) / 0.4 = 56.5 -> 56; (0.1 + 3) / 0.4 = 7.75 -> 7
    occ = raw_radar_occupancy(np.array([[10.2, -3.0, 0.1, 12.0, -1.5]], np.float32), GRID)
    assert occ.shape == GRID.shape and occ.dtype == np.float32
    assert np.argwhere(occ).tolist() == [[25, 56, 7]]
    assert occ[25, 56, 7] == 1.0


def test_raw_radar_drops_points_outside_and_invalid_rows():
    pts = np.array([[60.0, 0, 0, 1, 0], [10.0, 0, 3.5, 1, 0], [np.nan, 0, 0, 1, 0],
                    [10.2, -3.0, 0.1, 1, 0], [10.3, -2.9, 0.15, 5, 2]])  # last two share a voxel
    occ = raw_radar_occupancy(pts, GRID)
    assert occ.sum() == 1.0 and occ[25, 56, 7] == 1.0
    assert raw_radar_occupancy(np.zeros((0, 5)), GRID).sum() == 0.0
    with pytest.raises(RollsError, match="raw_radar: expected"):
        raw_radar_occupancy(np.zeros((4, 2)), GRID)
    with pytest.raises(RollsError, match="elevation_smear_deg"):
        raw_radar_occupancy(np.zeros((1, 5)), GRID, elevation_smear_deg=-1)


def test_raw_radar_elevation_smear_spreads_the_column():
    # Horizontal range hypot(10.2, 3.0) = 10.632 m, tan(2 deg) -> +-0.371 m: z in [-0.271, 0.471]
    # covers layers floor(2.729 / 0.4) = 6 .. floor(3.471 / 0.4) = 8.
    occ = raw_radar_occupancy(np.array([[10.2, -3.0, 0.1]]), GRID, elevation_smear_deg=2.0)
    assert np.argwhere(occ).tolist() == [[25, 56, 6], [25, 56, 7], [25, 56, 8]]
    # A point just above the grid still reaches its top layer through the smear.
    occ = raw_radar_occupancy(np.array([[20.0, 0.0, 3.2]]), GRID, elevation_smear_deg=1.0)
    assert np.argwhere(occ).tolist() == [[50, 64, 14]]  # 20 tan(1 deg) = 0.349 m: z down to 2.85


def test_raw_radar_column_renders_as_a_surface():
    # A smeared return at (20.2, 0.2) makes a vertical column; the ray through its centre line hits
    # it half a voxel in front of the centre (x = 20.0).
    occ = raw_radar_occupancy(np.array([[20.2, 0.2, 0.0]]), GRID, elevation_smear_deg=5.0)
    r = render_depth(occ, GRID, [0, 0.2, 0.0], np.array([[30.0, 0.2, 0.0]]))
    assert r.hit[0] and r.rendered_depth[0] == pytest.approx(20.0, abs=1e-3)


def test_method_registry_follows_the_paper_rows():
    assert list(METHODS) == ["also_l", "uno_l", "also_r", "uno_r", "raw_radar", "rolls_stage1", "rolls_stage2"]
    raw = get_method("raw_radar")
    assert not raw.learned and raw.train_config is None and raw.input == "radar"
    assert all(m.learned and m.train_config.startswith("params/train_") for n, m in METHODS.items() if n != "raw_radar")
    assert {m.input for n, m in METHODS.items() if n.endswith("_l")} == {"lidar"}
    with pytest.raises(RollsError, match="known: also_l"):
        get_method("uno")
    assert math.isclose(raw.occupancy(np.array([[10.2, -3.0, 0.1, 0, 0]]), GRID).sum(), 1.0)
