"""Rendered depth along LiDAR rays: geometry checked by hand on the paper grid (0.4 m voxels)."""
import math

import numpy as np
import pytest

from rolls_core.errors import RollsError
from rolls_core.eval.render import BISECT_ITERS, ray_box_intersection, render_depth, trilinear
from rolls_core.grid import GridSpec

GRID = GridSpec(z_range=(-3.0, 3.0))  # x [0, 51.2), y [-25.6, 25.6), z [-3, 3), 0.4 m: 128 x 128 x 15
TOL = 0.2 / 2**BISECT_ITERS  # bisection of one 0.2 m step


def wall_x(i_first: int, value_before: float | None = None) -> np.ndarray:
    """Occupancy 1 for voxels with x index >= i_first; optionally ``value_before`` just before it."""
    occ = np.zeros(GRID.shape, np.float32)
    occ[i_first:] = 1.0
    if value_before is not None:
        occ[i_first - 1] = value_before
    return occ


def test_wall_crossing_midway_between_centres():
    # Centres at x = 9.8 (0) and 10.2 (1): the trilinear value is 0.5 at x = 10.0.
    r = render_depth(wall_x(25), GRID, [0, 0, 0], np.array([[10.2, 0.0, 0.0], [20.0, 5.0, 1.0]]))
    assert r.hit.all()
    # The second ray meets the plane x = 10 at t = 10 |p| / p_x.
    np.testing.assert_allclose(r.rendered_depth, [10.0, 10.0 * math.sqrt(426) / 20], atol=TOL)
    np.testing.assert_allclose(r.measured_depth, [10.2, math.sqrt(426)])
    np.testing.assert_allclose(r.rendered_points()[:, 0], [10.0, 10.0], atol=TOL)


def test_trilinear_crossing_at_hand_computed_position():
    # Centre x = 10.2 holds 0.3, centre 10.6 holds 0.9: 0.5 is reached 1/3 of the way, at 10.3333.
    occ = np.zeros(GRID.shape, np.float32)
    occ[25], occ[26], occ[27:] = 0.3, 0.9, 1.0
    r = render_depth(occ, GRID, [0, 0, 0], np.array([[30.0, 0.0, 0.0], [30.0, -12.0, 2.0]]))
    x_cross = 10.2 + 0.4 * (0.5 - 0.3) / (0.9 - 0.3)
    np.testing.assert_allclose(r.rendered_points()[:, 0], [x_cross, x_cross], atol=TOL)


def test_trilinear_values_at_centres_between_and_at_border():
    occ = np.zeros(GRID.shape, np.float32)
    occ[25, 64, 7] = 1.0  # centre (10.2, 0.2, 0.0)
    pts = np.array([[10.2, 0.2, 0.0],        # at the centre
                    [10.3, 0.3, 0.1],        # 0.1 m = 1/4 voxel off on every axis: 0.75^3
                    [10.4, 0.2, 0.0],        # on the face between two centres: 0.5
                    [10.2, 0.2, 0.2]])
    np.testing.assert_allclose(trilinear(occ, GRID, pts), [1.0, 0.75**3, 0.5, 0.5], atol=1e-6)
    # Outside the outermost centres the border value is held.
    occ[0, :, :] = 0.7
    np.testing.assert_allclose(trilinear(occ, GRID, np.array([[0.0, 1.0, 1.0], [0.1, 1.0, 1.0]])), [0.7, 0.7], atol=1e-6)


def test_empty_grid_clamps_at_grid_exit():
    pts = np.array([[10.0, 0.0, 0.0],    # leaves through x = 51.2
                    [10.0, 10.0, 0.0],   # leaves through y = 25.6 at t = 25.6 sqrt(2)
                    [10.0, 0.0, 1.0]])   # leaves through z = 3 at t = 3 sqrt(101)
    r = render_depth(np.zeros(GRID.shape, np.float32), GRID, [0, 0, 0], pts)
    np.testing.assert_allclose(r.rendered_depth, [51.2, 25.6 * math.sqrt(2), 3 * math.sqrt(101)], rtol=1e-12)
    np.testing.assert_allclose(r.exit_depth, r.rendered_depth)
    assert not r.hit.any()
    # Same with occupancy that never reaches the threshold, and with skipping turned off.
    r2 = render_depth(np.full(GRID.shape, 0.49, np.float32), GRID, [0, 0, 0], pts, skip_empty=False)
    np.testing.assert_allclose(r2.rendered_depth, r.rendered_depth)


def test_ray_from_outside_the_grid_enters_through_the_box():
    origin = [-5.0, 0.0, 0.0]  # behind the grid (x < 0)
    pts = np.array([[10.0, 0.0, 0.0]])
    r = render_depth(wall_x(25), GRID, origin, pts)
    assert r.entry_depth[0] == pytest.approx(5.0)
    assert r.rendered_depth[0] == pytest.approx(15.0, abs=TOL)
    assert r.measured_depth[0] == pytest.approx(15.0)
    # Empty grid: the exit at x = 51.2.
    r = render_depth(np.zeros(GRID.shape, np.float32), GRID, origin, pts)
    assert r.rendered_depth[0] == pytest.approx(56.2)
    # Occupied right at the entry face: the first sample already reaches 0.5, d^ = entry.
    r = render_depth(wall_x(0), GRID, origin, pts)
    assert r.hit[0] and r.rendered_depth[0] == pytest.approx(5.0)


def test_ray_from_above_enters_through_the_top_face():
    origin = np.array([10.0, 0.0, 5.0])
    p = np.array([[10.0, 0.0, -1.0]])  # straight down: enters at z = 3 (t = 2)
    occ = np.zeros(GRID.shape, np.float32)
    occ[:, :, :4] = 1.0  # centres z <= -1.6 occupied, z = -1.2 free: crossing at z = -1.4
    r = render_depth(occ, GRID, origin, p)
    assert r.entry_depth[0] == pytest.approx(2.0)
    assert r.rendered_depth[0] == pytest.approx(6.4, abs=TOL)


def test_only_points_in_the_grid_count():
    pts = np.array([[10.0, 0.0, 0.0], [60.0, 0.0, 0.0], [10.0, 0.0, 3.5], [0.0, 0.0, 0.0], [5.0, -3.0, -2.0]])
    r = render_depth(np.zeros(GRID.shape, np.float32), GRID, [0, 0, 0], pts)
    assert r.ray_mask.tolist() == [True, False, False, False, True]  # the origin itself has no ray
    np.testing.assert_allclose(r.measured_points(), pts[[0, 4]])


def test_skipping_empty_space_gives_identical_depths():
    rng = np.random.default_rng(7)
    n = 4000
    pts = np.column_stack([rng.uniform(0, 51.2, n), rng.uniform(-25.6, 25.6, n), rng.uniform(-3, 3, n)])
    for seed in range(3):
        g = np.random.default_rng(seed)
        occ = (g.random(GRID.shape) < 0.002).astype(np.float32) * g.uniform(0.3, 1.0, GRID.shape).astype(np.float32)
        occ[:, :, 2] = 0.8  # ground
        origin = [0.0, 0.0, 0.0] if seed < 2 else [-3.0, 1.0, 4.0]
        fast = render_depth(occ, GRID, origin, pts)
        dense = render_depth(occ, GRID, origin, pts, skip_empty=False)
        chunked = render_depth(occ, GRID, origin, pts, chunk_rays=333)
        assert 0.05 < fast.hit.mean() < 1.0
        np.testing.assert_array_equal(fast.rendered_depth, dense.rendered_depth)
        np.testing.assert_array_equal(fast.hit, dense.hit)
        np.testing.assert_array_equal(fast.rendered_depth, chunked.rendered_depth)


def test_ray_box_intersection_by_hand():
    d = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    t0, t1 = ray_box_intersection([-1.0, 0.5, 0.5], d, [0, 0, 0], [2, 1, 1])
    np.testing.assert_allclose(t0[0:1], [1.0])
    np.testing.assert_allclose(t1[0:1], [3.0])
    assert t0[1] > t1[1]  # parallel to x but outside the x slab: a miss
    assert t0[2] > t1[2]


def test_accepts_torch_and_rejects_bad_input():
    torch = pytest.importorskip("torch")
    pts = np.array([[10.2, 0.0, 0.0]])
    r = render_depth(torch.from_numpy(wall_x(25)), GRID, [0, 0, 0], pts)
    assert r.rendered_depth[0] == pytest.approx(10.0, abs=TOL)
    with pytest.raises(RollsError, match="occupancy: expected shape"):
        render_depth(np.zeros((4, 4, 4)), GRID, [0, 0, 0], pts)
    with pytest.raises(RollsError, match="NaN"):
        render_depth(np.full(GRID.shape, np.nan), GRID, [0, 0, 0], pts)
    with pytest.raises(RollsError, match="step"):
        render_depth(wall_x(25), GRID, [0, 0, 0], pts, step=0.3)
    with pytest.raises(RollsError, match="origin"):
        render_depth(wall_x(25), GRID, [0, 0], pts)
    with pytest.raises(RollsError, match="points"):
        render_depth(wall_x(25), GRID, [0, 0, 0], np.zeros((3, 2)))


def test_matches_brute_force_sampling_with_the_public_trilinear():
    # An independent renderer: evaluate trilinear() at every lattice sample of every ray.
    grid = GridSpec(x_range=(0, 12.0), y_range=(-4.0, 4.0), z_range=(-2.0, 2.0), voxel_size=0.4)
    g = np.random.default_rng(3)
    occ = (g.random(grid.shape) < 0.1).astype(np.float32) * g.uniform(0.4, 1.0, grid.shape).astype(np.float32)
    origin = np.array([-1.0, 0.5, 0.3])  # outside the grid
    pts = np.column_stack([g.uniform(0, 12, 300), g.uniform(-4, 4, 300), g.uniform(-2, 2, 300)])
    r = render_depth(occ, grid, origin, pts)
    step = 0.2
    for i in range(len(r)):
        t0, t1 = r.entry_depth[i], r.exit_depth[i]
        ts = np.append(t0 + step * np.arange(int(np.ceil((t1 - t0) / step))), t1)
        vals = trilinear(occ, grid, origin + ts[:, None] * r.directions[i])
        above = np.flatnonzero(vals >= 0.5)
        if above.size == 0:
            assert not r.hit[i] and r.rendered_depth[i] == t1
            continue
        k = above[0]
        assert r.hit[i]
        lo = ts[k - 1] if k else ts[0]
        assert lo - 1e-6 <= r.rendered_depth[i] <= ts[k] + 1e-6
        # The refined depth sits on the 0.5 crossing.
        assert trilinear(occ, grid, origin + (r.rendered_depth[i] + 2 * TOL) * r.directions[i][None])[0] >= 0.5 - 1e-3
    assert 0.2 < r.hit.mean() < 1.0
