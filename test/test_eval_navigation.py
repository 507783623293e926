"""Navigation metrics on grids small enough to work out by hand: the observed truth of a ray,
the 3D / BEV / calibration / height numbers of a known prediction, the reference rows, and
``rolls eval`` writing them for every row."""
import json
import math

import numpy as np
import pytest

from rolls_core.geometry import from_xyz_rpy, invert
from rolls_core.eval.baselines import reference_prediction
from rolls_core.eval.navigation import (NavScene, ObservedTruth, Prediction, expected_calibration_error,
                                        ground_plane_z, navigation_metrics, observed_truth,
                                        published_grid, radar_height, radar_line_of_sight, terrain_ground)
from rolls_core.grid import GridSpec
from rolls_core.inference import ObstacleConfig

# 4 x 4 x 3 voxels of 1 m: x [0, 4), y [-2, 2), z [0, 3)
G = GridSpec.from_dict({"x_range": [0, 4], "y_range": [-2, 2], "z_range": [0, 3], "voxel_size": 1.0})
BAND_Z1 = ObstacleConfig(reference="grid", band=(1.0, 2.0))  # exactly the middle layer (k = 1)


def scene(visible=None, ground_z=0.5, radar=(0.0, 0.5, 1.5), ground=None):
    vis = np.ones(G.bev_shape, bool) if visible is None else visible
    ground = np.full(G.bev_shape, ground_z) if ground is None else ground
    return NavScene(np.asarray(radar, float), np.zeros(3), vis, ground, ground_z, "test")


def test_a_ray_along_x_marks_the_voxels_before_its_hit_free_and_the_hit_occupied():
    vis = np.ones(G.bev_shape, bool)
    vis[:, 3] = False  # the column y in [1, 2) lies outside the field of view
    hits = np.array([[3.5, 0.5, 1.5],   # voxel (3, 2, 1), reached along x from the origin
                     [1.5, 1.5, 0.5]])  # voxel (1, 3, 0): not visible, not scored
    t = observed_truth(hits, np.array([0.0, 0.5, 1.5]), G, scene(vis), BAND_Z1, np.random.default_rng(0),
                       free_margin=0.6)
    assert list(zip(*np.nonzero(t.occupied))) == [(3, 2, 1)]
    # samples up to 3.5 - 0.6 = 2.9 m: voxels x = 0, 1, 2 of the ray's row
    assert list(zip(*np.nonzero(t.free))) == [(0, 2, 1), (1, 2, 1), (2, 2, 1)]
    assert list(zip(*np.nonzero(t.bev_obstacle))) == [(3, 2)]
    assert list(zip(*np.nonzero(t.bev_free))) == [(0, 2), (1, 2), (2, 2)]
    assert t.top_z[3, 2] == pytest.approx(1.5) and np.isfinite(t.top_z).sum() == 1  # (1, 3) is not visible


def test_a_hit_wins_over_a_ray_that_crosses_its_voxel():
    # the second ray passes through (1, 2, 1), which holds the first ray's return
    hits = np.array([[1.5, 0.5, 1.5], [3.5, 0.5, 1.5]])
    t = observed_truth(hits, np.array([0.0, 0.5, 1.5]), G, scene(), BAND_Z1, np.random.default_rng(0),
                       free_margin=0.6)
    assert t.occupied[1, 2, 1] and t.occupied[3, 2, 1] and not t.free[1, 2, 1]
    assert t.free[0, 2, 1] and t.free[2, 2, 1]


def test_a_ray_onto_the_ground_stops_one_voxel_height_above_its_return():
    # from (0, 0.5, 2.5) down to a return at (3.5, 0.5, 0.5): z = 2.5 - 2 x / 3.5
    hits = np.array([[3.5, 0.5, 0.5]])
    band = ObstacleConfig(band=(0.25, 2.0))
    origin = np.array([0.0, 0.5, 2.5])
    on_ground = observed_truth(hits, origin, G, scene(ground_z=0.5), band, np.random.default_rng(0))
    # free only while z >= 0.5 + 1 (x <= 1.75): (0, 2, 2) for x < 0.875, (1, 2, 1) for x in [1, 1.75]
    assert sorted(map(tuple, np.argwhere(on_ground.free).tolist())) == [(0, 2, 2), (1, 2, 1)]
    # the same return 1 m over the ground is not ground: free up to 0.4 m before it (x = 3.15),
    # through (2, 2, 1) (x in [2, 2.625)) and the layer under it (x in [2.625, 3))
    above = observed_truth(hits, origin, G, scene(ground_z=-0.5), band, np.random.default_rng(0))
    assert sorted(map(tuple, np.argwhere(above.free).tolist())) == [(0, 2, 2), (1, 2, 1), (2, 2, 0), (2, 2, 1)]
    assert on_ground.occupied[3, 2, 0] and above.occupied[3, 2, 0]


def test_obstacles_are_hits_at_band_height_over_the_ground_under_their_column():
    ground = np.repeat((0.25 * np.arange(4))[:, None], 4, axis=1)  # rises 0.25 m per metre of x
    band = ObstacleConfig(band=(0.25, 2.0))  # above the ground
    hits = np.array([[3.5, 0.5, 0.9],    # 0.15 m over the ground at x = 3.5 (0.75): road
                     [1.5, -1.5, 0.9]])  # 0.65 m over the ground at x = 1.5 (0.25): an obstacle
    t = observed_truth(hits, np.array([0.0, 0.5, 2.5]), G, scene(ground=ground), band, np.random.default_rng(0))
    assert list(zip(*np.nonzero(t.bev_obstacle))) == [(1, 0)]
    flat = observed_truth(hits, np.array([0.0, 0.5, 2.5]), G, scene(ground_z=0.0), band, np.random.default_rng(0))
    assert list(zip(*np.nonzero(flat.bev_obstacle))) == [(1, 0), (3, 2)]  # a flat ground calls the road one


def test_terrain_truth_takes_each_columns_highest_ground_voxel():
    gt = np.zeros(G.shape, np.uint8)
    gt[:2, :, 0] = 1          # flat road in the first two rows of x (voxel centre z = 0.5)
    gt[2:, :, 1] = 1          # the road has risen one voxel further on (z = 1.5)
    gt[3, 3, 2] = 4           # a vehicle on it: not ground
    gt[1, 0, :] = 0           # a column without ground takes its nearest neighbour's
    z = terrain_ground(gt, G)
    assert z[0, 0] == 0.5 and z[2, 0] == 1.5 and z[3, 3] == 1.5 and z[1, 0] in (0.5, 1.5)
    assert terrain_ground(np.zeros(G.shape, np.uint8), G) is None
    # a return on the risen road (1.6 m: 0.1 m over it) is an obstacle above the plane, not above the terrain
    band = ObstacleConfig(band=(0.25, 2.0))
    hits = np.array([[3.5, 0.5, 1.6]])
    flat = observed_truth(hits, np.array([0.0, 0.5, 2.5]), G, scene(ground_z=0.0), band, np.random.default_rng(0))
    over = observed_truth(hits, np.array([0.0, 0.5, 2.5]), G, scene(ground_z=0.0), band, np.random.default_rng(0),
                          ground=z)
    assert flat.bev_obstacle[3, 2] and not over.bev_obstacle.any()


def test_the_ground_plane_of_a_pitched_lidar_rises_ahead():
    # LiDAR 1.85 m over base_link, pitched down by atan(0.1): T_base_lidar = Ry(p), t = (0, 0, 1.85)
    p = math.atan(0.1)
    t = from_xyz_rpy([0.0, 0.0, 1.85, 0.0, p, 0.0])
    z = ground_plane_z(t, np.array([[0.0, 0.0], [10.0, 3.0]]))
    # z = (sin(p) x - 1.85) / cos(p) = 0.1 x - 1.85 sqrt(1.01)
    assert z == pytest.approx([-1.85 * math.sqrt(1.01), 1.0 - 1.85 * math.sqrt(1.01)])
    ground = (t @ np.array([10.0, 3.0, z[1], 1.0]))[2]
    assert ground == pytest.approx(0.0, abs=1e-12)


def truth_by_hand():
    """2 observed occupied voxels, 4 observed free; BEV: 2 obstacle cells, 4 free cells."""
    occ = np.zeros(G.shape, bool)
    free = np.zeros(G.shape, bool)
    occ[0, 0, 1] = occ[0, 1, 1] = True
    free[1, 0, 1] = free[1, 1, 1] = free[1, 2, 1] = free[1, 3, 1] = True
    obst = np.zeros(G.bev_shape, bool)
    bfree = np.zeros(G.bev_shape, bool)
    obst[2, 0] = obst[2, 1] = True
    bfree[3, 0] = bfree[3, 1] = bfree[3, 2] = bfree[3, 3] = True
    top = np.full(G.bev_shape, np.nan)
    top[0, 0], top[0, 1] = 1.5, 2.5
    return ObservedTruth(occ, free, obst, bfree, top)


def prediction_by_hand():
    p = np.full(G.shape, 0.95, np.float32)  # unobserved voxels: whatever they hold is not scored
    p[0, 0, 1], p[0, 1, 1] = 0.9, 0.2  # occupied: one called (TP), one missed (FN)
    p[1, 0, 1], p[1, 1, 1], p[1, 2, 1], p[1, 3, 1] = 0.7, 0.1, 0.1, 0.3  # free: one called occupied (FP)
    g = np.full(G.bev_shape, 90, np.int8)  # cells without truth are not scored
    g[2, 0], g[2, 1] = 65, 10  # obstacles: published occupied (at the threshold), published free
    g[3, 0], g[3, 1], g[3, 2], g[3, 3] = 70, 24, 64, 25  # free: occupied, free, undecided, undecided
    h = np.full(G.bev_shape, 9.0, np.float32)
    h[0, 0], h[0, 1] = 1.0, 3.0
    return Prediction(p, g, h)


def test_metrics_of_a_known_prediction():
    m = navigation_metrics(prediction_by_hand(), truth_by_hand())
    assert m["obs_iou"] == pytest.approx(1 / 3)  # TP 1, FP 1, FN 1
    assert m["obs_precision"] == pytest.approx(1 / 2) and m["obs_recall"] == pytest.approx(1 / 2)
    assert m["obs_free_called_occupied"] == pytest.approx(1 / 4)
    # bins: 0.9 (occupied) |1 - 0.9|, 0.2 (occupied) |1 - 0.2|, 0.7 |0 - 0.7|, 0.1 0.1 (2 voxels) |0 - 0.1|,
    # 0.3 |0 - 0.3|: (0.1 + 0.8 + 0.7 + 2 * 0.1 + 0.3) / 6
    assert m["ece"] == pytest.approx(2.1 / 6, abs=1e-6)
    assert m["bev_obstacle_precision"] == pytest.approx(1 / 2)  # published occupied: (2, 0) right, (3, 0) wrong
    assert m["bev_obstacle_recall"] == pytest.approx(1 / 2) and m["bev_obstacle_f1"] == pytest.approx(1 / 2)
    assert m["bev_free_recall"] == pytest.approx(1 / 4)  # only 24 is free; 25 and 64 are undecided
    assert m["bev_obstacle_called_free"] == pytest.approx(1 / 2)
    assert m["bev_decided"] == pytest.approx(4 / 6)
    assert m["height_mae"] == pytest.approx(0.5)  # |1.0 - 1.5| and |3.0 - 2.5|
    assert "obs_gt_iou" not in m
    assert math.isnan(m["obs_band_iou"])  # no band given


def test_obstacle_metrics_within_one_cell_by_hand():
    """A wall of true obstacle cells at x = 3, y = 1..2, the free road in front of it (x = 2), a far
    free cell (0, 1): publishing the wall one cell nearer (x = 2) is wrong cell for cell but right
    within one cell; a published cell over the far road is wrong either way."""
    t = truth_by_hand()
    t.bev_obstacle = np.zeros(G.bev_shape, bool)
    t.bev_free = np.zeros(G.bev_shape, bool)
    t.bev_obstacle[3, 1:3] = True
    t.bev_free[2, :] = t.bev_free[0, 1] = True
    pred = prediction_by_hand()
    pred.obstacle_grid = np.zeros(G.bev_shape, np.int8)
    pred.obstacle_grid[2, 1:3] = 80  # the wall, one cell nearer
    m = navigation_metrics(pred, t)
    assert m["bev_obstacle_precision"] == 0.0 and m["bev_obstacle_recall"] == 0.0 and m["bev_obstacle_f1"] == 0.0
    assert m["bev_obstacle_precision_near"] == 1.0 and m["bev_obstacle_recall_near"] == 1.0
    assert m["bev_obstacle_f1_near"] == 1.0
    pred.obstacle_grid[0, 1] = 65  # the far road published occupied: 1 of 2 near
    pred.obstacle_grid[2, 2] = 0  # (3, 2) still has (2, 1), diagonally
    m = navigation_metrics(pred, t)
    assert m["bev_obstacle_precision_near"] == pytest.approx(1 / 2) and m["bev_obstacle_recall_near"] == 1.0
    assert m["bev_obstacle_f1_near"] == pytest.approx(2 / 3)
    pred.obstacle_grid[2, 1] = 0  # nothing near the wall: recall 0
    assert navigation_metrics(pred, t)["bev_obstacle_recall_near"] == 0.0


def test_band_iou_counts_only_the_observed_voxels_in_the_band():
    t = truth_by_hand()
    t.band = np.zeros(G.shape, bool)
    t.band[0, 0, 1] = t.band[1, 0, 1] = t.band[1, 1, 1] = True  # the TP, the FP and a free voxel left free
    t.band[2, 2, 2] = True  # not observed: not scored
    m = navigation_metrics(prediction_by_hand(), t)
    assert m["obs_band_iou"] == pytest.approx(1 / 2)  # TP 1, FP 1, FN 0 (the missed (0, 1, 1) is outside)
    assert m["obs_iou"] == pytest.approx(1 / 3)  # the full count is unchanged


def test_in_sight_metrics_score_only_the_obstacles_the_radar_could_see():
    t = truth_by_hand()
    t.in_sight = np.zeros(G.bev_shape, bool)
    t.in_sight[2, 0] = True  # of the two obstacles, the one published occupied is in sight
    m = navigation_metrics(prediction_by_hand(), t)
    assert m["bev_obstacle_in_sight"] == pytest.approx(1 / 2)
    assert m["bev_obstacle_recall_in_sight"] == 1.0 and m["bev_obstacle_called_free_in_sight"] == 0.0
    assert m["bev_obstacle_called_free"] == pytest.approx(1 / 2)  # over all obstacles, as before
    t.in_sight[:] = False
    t.in_sight[2, 1] = True  # now the one published free
    m = navigation_metrics(prediction_by_hand(), t)
    assert m["bev_obstacle_recall_in_sight"] == 0.0 and m["bev_obstacle_called_free_in_sight"] == 1.0
    assert math.isnan(m["bev_free_in_sight"]) and math.isnan(m["bev_free_recall_in_sight"])  # not computed


def test_free_in_sight_metrics_score_only_the_free_cells_the_radar_could_see():
    t = truth_by_hand()  # free cells (3, 0..3) published 70, 24, 64, 25
    t.free_in_sight = np.zeros(G.bev_shape, bool)
    t.free_in_sight[3, 1] = t.free_in_sight[3, 2] = True  # the free one and an undecided one
    m = navigation_metrics(prediction_by_hand(), t)
    assert m["bev_free_in_sight"] == pytest.approx(2 / 4)
    assert m["bev_free_recall_in_sight"] == pytest.approx(1 / 2)
    assert m["bev_free_recall"] == pytest.approx(1 / 4)  # over all free cells, as before


# 40 x 8 x 8 voxels of 0.5 m: x [0, 20), y [-2, 2), z [0, 4); a radar 0.75 m up
SIGHT = GridSpec.from_dict({"x_range": [0, 20], "y_range": [-2, 2], "z_range": [0, 4], "voxel_size": 0.5})
SIGHT_RADAR = np.array([0.0, 0.25, 0.75])


def test_line_of_sight_through_a_car_by_hand():
    car = np.zeros(SIGHT.shape, bool)
    car[10:14, 2:5, 0:3] = True  # x [5, 7), y [-1, 0.5), z [0, 1.5)
    targets = np.array([[10, 4, 1],   # the car's front face, centre (5.25, 0.25, 0.75): seen
                        [12, 4, 1],   # inside the car, behind its front: hidden by the front
                        [30, 4, 1],   # (15.25, 0.25, 0.75) behind the car at its height: hidden
                        [30, 4, 7],   # (15.25, 0.25, 3.75): the segment passes 2.2 m over the car's back
                        [30, 7, 1],   # (15.25, 1.75, 0.75): the segment passes the car's side (y 0.8 at x 5)
                        [30, 0, 1]])  # (15.25, -1.75, 0.75): crosses the car (y -0.4 at x 5)
    seen = radar_line_of_sight(targets, car, SIGHT, SIGHT_RADAR)
    assert seen.tolist() == [True, False, False, True, True, False]
    # a blocker within the margin before the target does not hide it: the wall it stands on
    wall = np.zeros(SIGHT.shape, bool)
    wall[29, 4, 1] = True  # the voxel just before (30, 4, 1): 0.5 m < 1.5 voxel edges
    assert radar_line_of_sight(targets[2:3], wall, SIGHT, SIGHT_RADAR).tolist() == [True]
    wall[26, 4, 1] = True  # 2 m before it: hides it
    assert radar_line_of_sight(targets[2:3], wall, SIGHT, SIGHT_RADAR).tolist() == [False]
    assert radar_line_of_sight(np.zeros((0, 3), int), car, SIGHT, SIGHT_RADAR).shape == (0,)
    many = np.tile(targets, (1000, 1))  # 6000 segments: two chunks, the same answers
    assert radar_line_of_sight(many, car, SIGHT, SIGHT_RADAR).tolist() == seen.tolist() * 1000


def test_observed_truth_marks_the_obstacle_hidden_behind_a_car_out_of_sight():
    band = ObstacleConfig(band=(0.25, 2.0))
    sc = NavScene(SIGHT_RADAR, np.zeros(3), np.ones(SIGHT.bev_shape, bool), np.zeros(SIGHT.bev_shape), 0.0, "test")
    x, z = np.meshgrid(np.arange(5.05, 7.0, 0.1), np.arange(0.3, 1.5, 0.1), indexing="ij")
    car = np.stack([x.ravel(), np.full(x.size, 0.25), z.ravel()], axis=1)  # a car's face along x, y = 0.25
    behind = np.array([[15.25, 0.25, 0.75]])  # seen by a LiDAR 1.85 m up, over the car
    t = observed_truth(np.concatenate([car, behind]), np.array([0.0, 0.25, 1.85]), SIGHT, sc, band,
                       np.random.default_rng(0))
    assert t.bev_obstacle[30, 4] and t.bev_obstacle[10, 4]
    assert t.in_sight[10, 4] and not t.in_sight[30, 4]
    assert not (t.in_sight & ~t.bev_obstacle).any()
    # the LiDAR's rays over the car mark free band voxels behind it (its rays cross z < 2 m there
    # only near the target) and in front of it; the radar sees the road before the car, not behind
    assert not (t.free_in_sight & ~t.bev_free).any()
    before = t.bev_free[2:9, 4]  # x [1, 4.5): between the radar and the car
    assert before.any() and t.free_in_sight[2:9, 4][before].all()
    after = t.bev_free[15:29, 4]  # x [7.5, 14.5): behind the car, at y = 0.25
    assert after.any() and not t.free_in_sight[15:29, 4][after].any()


def test_ground_truth_iou_counts_observed_voxels_only():
    from rolls_core.eval.metrics import occupancy_iou

    gt = np.zeros(G.shape, np.uint8)
    gt[0, 0, 1] = gt[1, 0, 1] = 2  # the two observed voxels predicted occupied
    gt[3, 3, 2] = 2  # unobserved; predicted 0.95 like all unobserved voxels
    pred = prediction_by_hand()
    assert navigation_metrics(pred, truth_by_hand(), gt)["obs_gt_iou"] == pytest.approx(1.0)
    assert occupancy_iou(pred.occupancy, gt) < 0.1  # the full volume: 3 of the 45 predicted voxels


def test_empty_truth_gives_nan_not_a_crash():
    t = ObservedTruth(*(np.zeros(G.shape, bool),) * 2, *(np.zeros(G.bev_shape, bool),) * 2,
                      np.full(G.bev_shape, np.nan))
    m = navigation_metrics(prediction_by_hand(), t)
    assert all(math.isnan(v) for v in m.values()), m


def test_calibration_error_is_zero_when_p_matches_the_occupied_share():
    p = np.full(20, 0.15)
    y = np.zeros(20, bool)
    y[:3] = True  # 3 of 20 = 0.15
    assert expected_calibration_error(p, y) == pytest.approx(0.0, abs=1e-12)
    assert expected_calibration_error([1.0, 1.0], [False, False]) == pytest.approx(1.0)  # p = 1: the last bin
    assert math.isnan(expected_calibration_error([], []))


def test_reference_rows_by_hand():
    s = scene(ground_z=1.2)
    all_occ = reference_prediction("all_occupied", np.zeros((0, 5)), G, s)
    assert all_occ.occupancy.min() == 1.0 and (all_occ.height_map == 3.0).all()  # z_max
    ground = reference_prediction("ground_prior", np.zeros((0, 5)), G, s)
    assert ground.occupancy[:, :, 1].min() == 1.0 and ground.occupancy.sum() == 16  # layer [1, 2) holds 1.2
    assert (ground.height_map == np.float32(1.2)).all()
    pts = np.array([[2.5, 0.5, 1.5, 10, 0], [2.5, 0.5, 0.3, 10, 0]], np.float32)
    # radar at (0.5, 0.5, 1.5), the point 2 m away: tan(a) = 0.5 smears z by +-1 m, layers 0..2
    smear = reference_prediction("raw_radar_smear", pts, G, scene(ground_z=1.2, radar=(0.5, 0.5, 1.5)),
                                 math.degrees(math.atan(0.5)))
    assert smear.occupancy[2, 2].tolist() == [1.0, 1.0, 1.0]
    assert smear.occupancy.sum() == 3 + 15  # the column, plus the ground layer's other 15 cells
    raw = reference_prediction("raw_radar", pts, G, s)
    assert raw.occupancy.sum() == 2 and raw.height_map[2, 2] == 1.5 and raw.height_map[0, 0] == np.float32(1.2)


def test_height_maps_of_rows_without_a_height_head():
    from rolls_core.inference import occupancy_height

    occ = np.zeros(G.shape, np.float32)
    occ[1, 1, 0] = occ[1, 1, 1] = 0.8
    occ[2, 2, 0] = 0.4  # below 0.5: not occupied
    occ[3, 3, 0] = 0.9  # layer 0 only: its centre (0.5) lies below a ground at 0.75
    h = occupancy_height(occ, G, ground_z=0.25)
    assert h[1, 1] == 1.5 and h[2, 2] == 0.25 and h[0, 0] == 0.25  # the centre of layer 1
    assert occupancy_height(occ, G, ground_z=0.75)[3, 3] == 0.75 and h[3, 3] == 0.5
    r = radar_height(np.array([[1.5, -1.5, 0.1], [1.5, -1.5, 2.2]]), G, ground_z=0.25)
    assert r[1, 0] == pytest.approx(2.2) and r[3, 3] == 0.25
    assert radar_height(np.array([[1.5, -1.5, 0.1]]), G, ground_z=0.25)[1, 0] == 0.25  # below the ground


def test_the_ground_slab_is_the_layer_holding_the_ground():
    from rolls_core.eval.navigation import ground_slab

    assert ground_slab(G, 1.5)[:, :, 1].min() == 1.0 and ground_slab(G, 1.5).sum() == 16  # 1.5 lies in (1, 2]
    assert ground_slab(G, 1.0)[:, :, 0].min() == 1.0 and ground_slab(G, 1.0).sum() == 16  # on a boundary: below
    assert ground_slab(G, 3.2).sum() == 0 and ground_slab(G, -0.1).sum() == 0  # outside the grid


def test_published_grid_of_a_reference_row_is_the_band_inside_the_field_of_view():
    vis = np.zeros(G.bev_shape, bool)
    vis[:2] = True
    s = scene(vis)
    occ = np.zeros(G.shape, np.float32)
    occ[0, 0, 1] = 0.7  # in the band (layer 1)
    occ[1, 1, 2] = 0.9  # above it
    g = published_grid(G, BAND_Z1, occ, s)
    assert g[0, 0] == 70 and g[1, 1] == 0 and (g[2:] == -1).all()
    # a radar return in the band is never published free
    g = published_grid(G, BAND_Z1, occ, s, np.array([[1.5, -0.5, 1.5]]))
    assert g[1, 1] == BAND_Z1.return_floor


# ---- rolls eval end to end ----------------------------------------------------------------

@pytest.fixture(scope="module")
def report(tmp_path_factory):
    import torch

    from rolls_core import checkpoint
    from rolls_core.cli import main
    from rolls_core.model import ModelConfig, RollsNet
    from simdata import make_sim_bag

    root = tmp_path_factory.mktemp("nav")
    bag = make_sim_bag(root, frames=3)
    grid = GridSpec.from_dict({"x_range": [0, 16.0], "y_range": [-6.4, 6.4], "z_range": [-0.2, 5.8], "voxel_size": 0.4,
                               "frame_id": "base_footprint", "ground_aligned": True})
    torch.manual_seed(0)
    small = ModelConfig(point_channels=(8,), pool_groups=(2, 2, 2), plane_channels=8, backbone_channels=(8, 16),
                        tpv_channels=8, occ_hidden=(16,))
    ckpt = checkpoint.save(root / "s1.pt", RollsNet(small, grid).eval(), stage="stage1")
    out = root / "report"
    assert main(["eval", "--quiet", "--checkpoint", str(ckpt), "--bag", str(bag), "--out", str(out)]) == 0
    return {"out": out, "bag": bag, "res": json.loads((out / "metrics.json").read_text())}


NAV_KEYS = ("obs_iou", "obs_precision", "obs_recall", "obs_free_called_occupied", "ece", "bev_obstacle_precision",
            "bev_obstacle_recall", "bev_obstacle_f1", "bev_obstacle_precision_near", "bev_obstacle_recall_near",
            "bev_obstacle_f1_near", "bev_free_recall", "bev_obstacle_called_free", "bev_decided",
            "bev_obstacle_in_sight", "bev_obstacle_recall_in_sight", "bev_obstacle_called_free_in_sight",
            "bev_free_in_sight", "bev_free_recall_in_sight", "height_mae", "obs_gt_iou", "obs_band_iou")


def test_rolls_eval_writes_navigation_metrics_for_every_row(report):
    res = report["res"]
    rows = {"rolls_stage1", "rolls_stage1_no_input", "all_occupied", "ground_prior", "raw_radar", "raw_radar_smear"}
    seq = report["bag"].name
    assert set(res["mean"]) == rows and set(res["sequences"][seq]) == rows
    for name in rows:
        for k in NAV_KEYS + ("CD", "IoU"):
            assert k in res["mean"][name] and k in res["sequences"][seq][name], (name, k)
    a = res["mean"]["all_occupied"]
    assert a["obs_recall"] == 1.0 and a["obs_free_called_occupied"] == 1.0
    assert a["bev_obstacle_recall"] == 1.0 and a["bev_free_recall"] == 0.0 and a["bev_decided"] == 1.0
    assert 0.0 < a["obs_precision"] == a["obs_iou"] < 1.0  # the occupied share of the observed voxels
    gp = res["mean"]["ground_prior"]
    assert gp["bev_obstacle_recall"] == 0.0 and gp["bev_obstacle_called_free"] == 1.0
    assert gp["obs_recall"] > 0.0  # the ground layer holds hits
    assert gp["obs_precision"] == 1.0  # rays onto the ground leave its layer unscored, not free
    assert gp["obs_band_iou"] == 0.0  # it puts nothing in the band
    assert 0.0 < a["obs_band_iou"] < 1.0
    sc = res["navigation"]["scenes"][seq]
    assert sc["ground_source"] == "grid" and sc["ground_z"] == 0.0  # the base frame's ground
    np.testing.assert_allclose(sc["radar_xyz"], [3.6, 0.15, 0.7], atol=1e-6)  # the simulator's radar mount


@pytest.mark.parametrize("with_tf", [True, False])
def test_a_lidar_frame_grid_finds_the_simulators_ground(report, tmp_path, with_tf):
    """base_link sits on the ground in the simulator: on a legacy LiDAR-frame grid the ground under
    each column is where base_link's z = 0 lands in the LiDAR frame, worked out here from the
    simulator's mounts; from /tf_static, or within 5 cm by the ground fit where the bag has no base frame."""
    from rolls_core.config import from_dict
    from rolls_core.data import LabelsConfig
    from rolls_core.data.bags import iter_paired_scans
    from rolls_core.eval.navigation import scene_from_bag
    from rolls_core.inference import FovConfig
    from simdata import small_config

    sim = small_config(frames=3)
    lidar = from_xyz_rpy([*sim.lidar_extrinsic.xyz, *np.radians(sim.lidar_extrinsic.rpy_deg)])  # T_base_lidar
    cfg = from_dict(LabelsConfig, {"grid": {"frame_id": "lidar", "ground_aligned": False, "z_range": [-3, 3]}})
    bag = report["bag"]
    if not with_tf:
        from rolls_core.sim.ego import Rigid
        from test_data_base_frame import rewrite_tf_static

        t_lidar_radar = Rigid.from_extrinsic(sim.lidar_extrinsic).inverse() @ Rigid.from_extrinsic(sim.radar_extrinsic)
        bag = rewrite_tf_static(bag, tmp_path / "bare", [("lidar", "radar", t_lidar_radar)])
    rep = {}
    scan = next(iter_paired_scans(bag, cfg, rep))
    sc = scene_from_bag(bag, rep, cfg.grid, FovConfig(), ObstacleConfig(), scan.lidar)
    assert sc.ground_source == ("tf_static" if with_tf else "ground_fit")
    for i, j in ((0, 0), (100, 20), (127, 127)):
        x, y = cfg.grid.axis_centers(0)[i], cfg.grid.axis_centers(1)[j]
        assert (lidar @ np.array([x, y, sc.ground[i, j], 1.0]))[2] == pytest.approx(0.0, abs=1e-9 if with_tf else 0.05)
    assert sc.ground[127, 64] > sc.ground[0, 64] + 0.5  # the LiDAR is pitched 1.2 deg: the road rises ahead
    assert (invert(lidar) @ np.array([*sim.radar_extrinsic.xyz, 1.0]))[:3] == pytest.approx(sc.radar_xyz, abs=1e-5)


def test_rolls_eval_report_says_where_a_model_loses(report):
    md = (report["out"] / "report.md").read_text()
    assert "## Navigation" in md and "| Ground prior |" in md and "| Raw radar + smear |" in md
    assert "| Ours-stage1 (no input) |" in md
    plain = [line for line in md.splitlines() if line.startswith("- obs_iou:")]
    assert len(plain) == 1 and ("loses to" in plain[0] or "no learned model loses" in plain[0])
    figs = sorted(p.name for p in (report["out"] / "figures").iterdir())
    assert "rolls_stage1_grid.png" in figs and "all_occupied.png" not in figs


def test_rolls_eval_terrain_truth(report, tmp_path):
    """The truth stands on each frame's terrain by default (the simulator's bag has its ground
    truth, so no frame falls back to the plane); --truth-ground plane scores the same rows over
    the base frame's z = 0 plane, recorded, and on this flat world the 3D metrics do not change.
    With --ground-estimate terrain every row's band follows the terrain too, recorded."""
    from rolls_core.cli import main

    out = tmp_path / "plane"
    ckpt = report["res"]["methods"]["rolls_stage1"]["checkpoint"]
    assert main(["eval", "--quiet", "--no-figures", "--checkpoint", ckpt, "--bag", str(report["bag"]), "--out", str(out),
                 "--truth-ground", "plane", "--ground-estimate", "terrain"]) == 0
    res = json.loads((out / "metrics.json").read_text())
    assert res["navigation"]["truth_ground"] == "plane" and report["res"]["navigation"]["truth_ground"] == "terrain"
    assert res["navigation"]["obstacle"]["ground_estimate"] == "terrain"
    assert report["res"]["navigation"]["obstacle"]["ground_estimate"] == "auto"
    seq = report["bag"].name
    assert "terrain_fallback" not in report["res"]["gt_source"][seq]  # the simulator's bag has its ground truth
    terrain, plane = report["res"]["mean"]["rolls_stage1"], res["mean"]["rolls_stage1"]
    assert plane["obs_iou"] == pytest.approx(terrain["obs_iou"])
    assert all(0.0 <= plane[k] <= 1.0 for k in ("bev_free_recall", "bev_decided") if math.isfinite(plane[k]))
    assert "each frame's terrain" in (report["out"] / "report.md").read_text()
    assert "z = 0 plane" in (out / "report.md").read_text()


def test_rolls_eval_without_ground_truth_stands_on_the_plane(tmp_path):
    """A recorded bag with neither the simulator's ground truth nor labelled LiDAR (a wall 10 m
    ahead): under the default terrain truth every frame falls back to the z = 0 plane, counted
    per bag and said in the report."""
    from rolls_core.cli import main
    from test_data_bags import MS, write_bag

    tf = [("base_footprint", "base_link", (0.0, 0.0, 0.0), (0, 0, 0, 1)),
          ("base_link", "lidar", (0.0, 0.0, 1.0), (0, 0, 0, 1)), ("base_link", "radar", (2.0, 0.0, 0.5), (0, 0, 0, 1))]
    bag = write_bag(tmp_path / "wall", [0, 100 * MS, 200 * MS], [0, 100 * MS, 200 * MS], tf=tf,
                    radar_pts=((8.0, 0.0, 0.5, 7.0, 1.5),))
    out = tmp_path / "report"
    assert main(["eval", "--quiet", "--no-figures", "--bag", str(bag), "--out", str(out)]) == 0
    res = json.loads((out / "metrics.json").read_text())
    assert res["navigation"]["truth_ground"] == "terrain"
    assert res["gt_source"][bag.name] == {"none": 3, "terrain_fallback": 3}
    assert "3 frames without ground truth on the base frame's z = 0 plane" in (out / "report.md").read_text()


def test_rolls_eval_without_the_shadow(report, tmp_path):
    """--occlusion off: the same frames scored on grids without the shadow (recorded); only free
    cells turn -1 under it, so the 3D metrics and the obstacle precision / recall are the same and
    the free recall and the obstacles published free are at least as high without it."""
    from rolls_core.cli import main

    out = tmp_path / "off"
    ckpt = report["res"]["methods"]["rolls_stage1"]["checkpoint"]
    assert main(["eval", "--quiet", "--no-figures", "--checkpoint", ckpt, "--bag", str(report["bag"]), "--out", str(out),
                 "--occlusion", "off"]) == 0
    res = json.loads((out / "metrics.json").read_text())
    assert res["navigation"]["obstacle"]["occlusion"] == "off"
    assert report["res"]["navigation"]["obstacle"]["occlusion"] == "unknown"
    assert "the grids carry no shadow" in (out / "report.md").read_text()
    assert "-1 in the radar's shadow" in (report["out"] / "report.md").read_text()
    for row in ("rolls_stage1", "raw_radar_smear"):
        on, off = report["res"]["mean"][row], res["mean"][row]
        for k in ("obs_iou", "bev_obstacle_precision", "bev_obstacle_recall"):
            assert off[k] == pytest.approx(on[k], nan_ok=True), (row, k)
        for k in ("bev_free_recall", "bev_obstacle_called_free", "bev_decided"):
            if math.isfinite(on[k]):
                assert off[k] >= on[k] - 1e-12, (row, k)


def test_eval_default_says_what_the_radar_could_see():
    from script_loader import load_script

    mod = load_script("eval_default")
    row = {"bev_obstacle_in_sight": 0.579, "bev_free_in_sight": 0.729, "bev_free_recall_in_sight": 0.846}
    assert mod.sight_lines(row) == ["In the radar's line of sight: 58% of the observed obstacle cells, 73% of the "
                                    "observed free cells (85% of those published free) (`_in_sight`: scored over "
                                    "those only).", ""]
    # a report from before the free cells were scored: only the obstacles; none at all: nothing
    assert mod.sight_lines({"bev_obstacle_in_sight": 0.579})[0].endswith("obstacle cells (`_in_sight`: scored over "
                                                                         "those only).")
    assert mod.sight_lines({"bev_obstacle_in_sight": float("nan")}) == [] and mod.sight_lines({}) == []
