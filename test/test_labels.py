"""LiDAR pseudo labels: query geometry by hand, height map and radar mask against brute force."""
import numpy as np
import pytest

from rolls_core.errors import RollsError
from rolls_core.grid import GridSpec
from rolls_core.labels import QueryConfig, height_map, occupancy_queries, radar_mask


def test_queries_on_one_ray_by_hand():
    # One LiDAR point 10 m ahead of the sensor: every query lies on the x axis.
    cfg = QueryConfig(num_queries=1000, occupied_fraction=0.5, near_empty_fraction=0.25, surface_offset=0.1)
    q, lab = occupancy_queries(np.array([[10.0, 0.0, 0.0]]), np.zeros(3), np.random.default_rng(0), cfg)
    assert q.shape == (1000, 3) and lab.shape == (1000,) and q.dtype == np.float32
    np.testing.assert_allclose(q[:, 1:], 0.0, atol=1e-6)
    x = q[:, 0]
    occ, near, far = x[:500], x[500:750], x[750:]
    assert np.all(lab[:500] == 1) and np.all(lab[500:] == 0)
    assert np.all((occ > 10.0) & (occ <= 10.1 + 1e-5))   # R+ = p + r u, r in (0, 0.1]
    assert np.all((near >= 10.0 - 0.1 - 1e-5) & (near < 10.0))  # R- = p - r u
    assert np.all((far > 0.0) & (far < 10.0))             # uniform on the ray
    # r ~ U(0, d]: the mean offset is d/2 = 5 cm, far-empty mean 5 m
    assert abs((occ - 10).mean() - 0.05) < 0.01
    assert abs(far.mean() - 5.0) < 0.5


def test_queries_follow_the_ray_direction_from_an_offset_origin():
    origin = np.array([1.0, -2.0, 0.5])
    p = np.array([[4.0, 2.0, 0.5]])  # 5 m away along (0.6, 0.8, 0)
    cfg = QueryConfig(num_queries=64, occupied_fraction=1.0, near_empty_fraction=0.0, surface_offset=0.5)
    q, lab = occupancy_queries(p, origin, np.random.default_rng(1), cfg)
    d = q - origin
    dist = np.linalg.norm(d, axis=1)
    np.testing.assert_allclose(d / dist[:, None], np.tile([0.6, 0.8, 0.0], (64, 1)), atol=1e-5)
    assert np.all((dist > 5.0) & (dist <= 5.5 + 1e-5)) and np.all(lab == 1)


def test_queries_are_inside_the_grid_and_fixed_in_number():
    grid = GridSpec()
    rng = np.random.default_rng(2)
    pts = rng.uniform([-20, -40, -5], [70, 40, 5], size=(5000, 3))  # many outside the grid
    cfg = QueryConfig(num_queries=777)
    q, lab = occupancy_queries(pts, np.zeros(3), rng, cfg, grid)
    assert q.shape == (777, 3) and grid.in_bounds(q).all()
    assert int(lab.sum()) == cfg.counts()[0] == 388


def test_queries_are_a_pure_function_of_the_rng():
    pts = np.random.default_rng(3).uniform([1, -10, -2], [40, 10, 2], size=(300, 3))
    a = occupancy_queries(pts, np.zeros(3), np.random.default_rng(7))
    b = occupancy_queries(pts, np.zeros(3), np.random.default_rng(7))
    np.testing.assert_array_equal(a[0], b[0])


def test_queries_without_points_in_the_grid_fail_clearly():
    with pytest.raises(RollsError, match="no LiDAR point inside the grid"):
        occupancy_queries(np.array([[-5.0, 0, 0]]), np.zeros(3), np.random.default_rng(0))
    with pytest.raises(RollsError, match="sum to <= 1"):
        QueryConfig(occupied_fraction=0.8, near_empty_fraction=0.5).validate()


@pytest.mark.parametrize("ground_aligned", [True, False])
def test_height_map_matches_a_brute_force_loop(ground_aligned):
    grid = GridSpec(x_range=(0, 8), y_range=(-4, 4), z_range=(-2, 2), voxel_size=0.5, ground_aligned=ground_aligned)
    rng = np.random.default_rng(4)
    pts = rng.uniform([-1, -5, -3], [9, 5, 3], size=(3000, 3))
    h, v = height_map(pts, grid)
    assert h.shape == v.shape == (16, 16) and h.dtype == np.float32
    ref = np.full((16, 16), -np.inf)
    for x, y, z in pts:
        if 0 <= x < 8 and -4 <= y < 4 and -2 <= z < 2:
            i, j = int(np.floor(x / 0.5)), int(np.floor((y + 4) / 0.5))
            ref[i, j] = max(ref[i, j], z)
    np.testing.assert_array_equal(v, np.isfinite(ref))
    if ground_aligned:  # metres above the ground z = 0; a top below the ground reads 0
        np.testing.assert_allclose(h[v], np.maximum(ref[v], 0.0), atol=1e-5)
    else:  # legacy: height above z_min = -2
        np.testing.assert_allclose(h[v], ref[v] + 2.0, atol=1e-5)
    assert np.all(h[~v] == 0) and np.all(h >= 0)


def test_height_map_single_point_by_hand():
    grid = GridSpec()  # 0.4 m cells from (0, -25.6, -0.4), ground-aligned
    h, v = height_map(np.array([[10.1, 0.1, 1.25], [10.3, 0.3, -0.5]]), grid)  # the second below the grid
    assert v.sum() == 1 and v[25, 64]
    assert h[25, 64] == pytest.approx(1.25)  # 1.25 m above the ground


def test_radar_mask_marks_exactly_the_cells_with_radar_points():
    grid = GridSpec(x_range=(0, 4), y_range=(-2, 2), z_range=(-1, 1), voxel_size=1.0)
    pts = np.array([[0.5, -1.5, 0.0, 3.0, 1.0], [0.7, -1.2, 0.5, 1, 1], [3.9, 1.9, -0.9, 1, 1],
                    [5.0, 0.0, 0.0, 1, 1], [2.0, 0.0, 1.5, 1, 1]])  # last two outside the grid
    m = radar_mask(pts, grid)
    expected = np.zeros((4, 4), bool)
    expected[0, 0] = expected[3, 3] = True
    np.testing.assert_array_equal(m, expected)
    assert not radar_mask(np.zeros((0, 5)), grid).any()
