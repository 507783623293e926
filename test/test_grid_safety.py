"""The published grid never calls the unknown free: blind scans, the mounting ground, the band
inside the grid, radar returns at obstacle height, the shadow behind an obstacle, and
/rolls/occupancy_3d's size."""
from __future__ import annotations

import numpy as np
import pytest

from rolls_core import checkpoint
from rolls_core.errors import RollsError
from rolls_core.grid import GridSpec
from rolls_core.inference import ObstacleConfig, Predictor, obstacle_band
from rolls_ros.params import NodeConfig
from msg_adapters import rosbags_diagnostic_classes
from rolls_ros.pipeline import OccupancyPipeline
from rolls_ros.topics import OCCUPANCY_3D_TOPIC, OCCUPANCY_TOPIC
from test_node_support import SIM_LIDAR_IN_BASE, SIM_LIDAR_PARAMS

# the bundled model's legacy LiDAR-frame grid: 128 x 128 x 15 voxels of 0.4 m, z in [-3, 3): layer k spans
# [-3 + 0.4 k, -2.6 + 0.4 k)
PAPER = GridSpec(z_range=(-3.0, 3.0), frame_id="lidar", ground_aligned=False)
XYZ = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("power", "<f4"), ("doppler", "<f4")])


@pytest.fixture(scope="module")
def bundled():
    return checkpoint.load(None, map_location="cpu")


@pytest.fixture(scope="module")
def legacy(tmp_path_factory):
    """A random-weights model on the legacy LiDAR-frame grid (:data:`PAPER`), placed at the
    simulator's LiDAR mount: the geometry checks need no trained weights."""
    import torch

    from rolls_core.model import ModelConfig, RollsNet

    torch.manual_seed(0)
    path = checkpoint.save(tmp_path_factory.mktemp("legacy") / "legacy.pt", RollsNet(ModelConfig(), PAPER),
                           model_id="legacy-test")
    return checkpoint.load(path, map_location="cpu")


def _pipeline(ckpt, values: dict | None = None):
    from msg_adapters import rosbags_classes

    c = rosbags_classes()
    cfg = NodeConfig().replace({**SIM_LIDAR_PARAMS, **(values or {})})
    pred = Predictor(ckpt, threads=1, obstacle=cfg.obstacle, grid_in_base=cfg.grid_in_base)
    return OccupancyPipeline(pred, cfg, c, rosbags_diagnostic_classes(c.typestore)), c


def _cloud(c, rows, stamp=(7, 0)):
    from msg_adapters import numpy_to_pointcloud2

    pts = np.zeros(len(rows), XYZ)
    for i, r in enumerate(rows):
        pts[i] = r
    return numpy_to_pointcloud2(pts, c.header("radar", stamp), classes=c)


def test_blind_scans_publish_unknown_in_every_cell(bundled):
    from msg_adapters import occupancy_grid_to_numpy

    p, c = _pipeline(bundled)
    nan = float("nan")
    clouds = {"empty": _cloud(c, []), "all NaN": _cloud(c, [(nan, 0, 0, 10, 0), (1, nan, 0, 10, 0)]),
              # radar frame x 200 m: grid x about 202 m, past the grid's 51.2 m
              "all outside": _cloud(c, [(200, 0, 0, 10, 0), (210, 5, 1, 12, 0)])}
    emitted = []
    for name, msg in clouds.items():
        out = p.process(msg, lambda topic, m: emitted.append(topic))
        assert set(out.messages) == {OCCUPANCY_TOPIC} and out.result is None and out.blind, name
        grid = occupancy_grid_to_numpy(out.messages[OCCUPANCY_TOPIC]).grid
        assert grid.shape == (128, 128) and (grid == -1).all(), name  # unknown, never 0
        assert out.stamp_ns == 7_000_000_000
    assert emitted == [OCCUPANCY_TOPIC] * 3
    assert p.stats.counters["blind_scans"] == 3 and p.stats.errors["blind"] == 3
    assert "none of its 2 points lies inside the grid" in p.stats.last_error
    status = p.diagnostics((8, 0)).status[0]
    assert status.level == 1 and "none of its 2 points" in status.message
    assert {kv.key: kv.value for kv in status.values}["blind_scans"] == "3"
    # one point inside the grid is a scan: the field of view is published, not unknown
    out = p.process(_cloud(c, [(10, 0, 0, 10, 0)]))
    grid = occupancy_grid_to_numpy(out.messages[OCCUPANCY_TOPIC]).grid
    assert not out.blind and (grid >= 0).sum() == out.result.visible.sum() > 1000  # a lone return: no shadow


def test_a_band_outside_the_grid_is_refused_at_start(legacy):
    # the legacy grid: the LiDAR frame, 1.85 m above the ground. A radar mounted 4.5 m up sits at
    # LiDAR z 2.65 (inside), but 5 m up at 3.15 m: above the grid's top, 3 m
    with pytest.raises(RollsError, match=r"radar pose: the radar at .* lies outside the grid .* z \[-3, 3\) m"):
        _pipeline(legacy, {"radar_to_grid.xyz": [3.6, 0.15, 5.0]})
    # a grid-referenced band above the grid's top, 3 m
    with pytest.raises(RollsError, match=r"obstacle band: z \[5, 6\] m lies outside"):
        Predictor(legacy, obstacle={"reference": "grid", "band": [5.0, 6.0]}, grid_in_base=SIM_LIDAR_IN_BASE)
    with pytest.raises(RollsError, match="not above the ground"):
        Predictor(legacy, obstacle={"ground_z": 0.5}, grid_in_base=SIM_LIDAR_IN_BASE)  # above the radar
    with pytest.raises(RollsError, match="return_floor must be in 25..100"):
        Predictor(legacy, obstacle={"return_floor": 20})
    # at run time: the pose is checked before the parameter is taken; a refused pose changes nothing
    p, _ = _pipeline(legacy)
    # the default mount, 0.7 m above the ground: the base ground plane under the radar in the LiDAR frame
    assert p.predictor.mount_ground_z == pytest.approx(-1.098631 - 0.7, abs=1e-3)
    before = p.predictor.mount_ground_z
    with pytest.raises(RollsError, match="on or below the ground"):
        p.check_pose(p.config.replace({"radar_to_grid.xyz": [3.6, 0.15, -0.1]}))
    with pytest.raises(RollsError):
        p.predictor.set_radar_pose([3.6, 0.15, 5.0], [0, 0, 0])
    assert p.predictor.mount_ground_z == before


def _street():
    """Paper grid at 0.02 (free) with a box of 0.95 at x [10, 11.2), y [0, 1.2), layers 3..4
    (z [-1.8, -1.0)), standing on a ground at z -1.8."""
    occ = np.full(PAPER.shape, 0.02, np.float32)
    occ[25:28, 64:67, 3:5] = 0.95
    return occ


def test_the_mounting_ground_is_used_when_the_frame_estimate_is_off():
    vis = np.ones(PAPER.bev_shape, bool)
    occ = _street()
    occ[:, :, 14] = 0.9  # only the top layer [2.6, 3.0) occupied: the frame's estimate is the grid's top, 3.0
    grid, ground = obstacle_band(PAPER, ObstacleConfig(), occ, vis, -1.8)
    # 4.8 m off the mounting ground: refused. The band over -1.8 is z -1.55 .. 0.2, layers 3..7
    assert ground == pytest.approx(-1.8)
    assert (grid[25:28, 64:67] == 95).all() and grid[0, 0] == 2 and grid[100, 100] == 2
    # an estimate within max_ground_deviation_m (0.4) is taken: ground layer 2 [-2.2, -1.8) occupied
    occ = _street()
    occ[:, :, :3] = 0.9
    for mount, expected in ((-1.5, -1.8), (-2.1, -1.8), (-1.3, -1.3), (-2.3, -2.3)):
        _, ground = obstacle_band(PAPER, ObstacleConfig(), occ, vis, mount)
        assert ground == pytest.approx(expected), mount  # 0.3 m off: the estimate; 0.5 m off: the mount


def test_the_predictor_reports_which_ground_it_used(bundled):
    pred = Predictor(bundled, threads=1, grid_in_base=SIM_LIDAR_IN_BASE)
    mount = pred.mount_ground_z
    r = pred.predict(np.zeros((0, 5), np.float32))
    assert r.ground_source in ("mount", "frame")  # a legacy grid: the frame's estimate may be taken
    assert abs(r.ground_z - mount) <= 0.4 + 1e-9 and (r.ground_source == "mount") == (r.ground_z == mount)
    r = Predictor(bundled, threads=1, obstacle={"reference": "grid", "band": [-1.5, 0.0]},
                  grid_in_base=SIM_LIDAR_IN_BASE).predict(np.zeros((0, 5), np.float32))
    assert r.ground_z is None and r.ground_source is None


def test_a_radar_return_at_obstacle_height_is_never_free():
    vis = np.ones(PAPER.bev_shape, bool)
    vis[:, :10] = False
    occ = _street()
    occ[:, :, 2] = 0.9  # the ground: layer 2 [-2.2, -1.8), so the band is z -1.55 .. 0.2
    nan = np.nan
    returns = np.array([[14.2, 0.2, -1.0, 10, 0],    # 0.8 m above the ground: cell (35, 64) -> 65
                        [14.3, 0.3, -0.9, 10, 0],    # the same cell again
                        [16.2, 0.2, -1.75, 10, 0],   # 0.05 m above the ground: below the band, stays 2
                        [18.2, 0.2, 0.5, 10, 0],     # 2.3 m above the ground: above the band, stays 2
                        [10.5, 0.5, -1.2, 10, 0],    # inside the box: stays 95
                        [20.2, -24.6, -1.0, 10, 0],  # a return outside the field of view: stays -1
                        [nan, 0.2, -1.0, 10, 0],
                        [60.0, 0.2, -1.0, 10, 0]])   # outside the grid
    grid, ground = obstacle_band(PAPER, ObstacleConfig(), occ, vis, -1.8, returns)
    assert ground == pytest.approx(-1.8)
    assert grid[35, 64] == 65 and grid[40, 64] == 2 and grid[45, 64] == 2 and grid[26, 65] == 95
    assert grid[50, 2] == -1
    assert (grid == 65).sum() == 1 and (grid == 95).sum() == 9
    floored, _ = obstacle_band(PAPER, ObstacleConfig(return_floor=50), occ, vis, -1.8, returns)
    assert floored[35, 64] == 50 and floored[26, 65] == 95  # 50: never free, not occupied to Nav2


def _returns_published_free(p, msg, result) -> float | None:
    """Share of visible cells holding a return 0.25 .. 2 m above the mounting ground that the
    grid publishes free (< 25); None when no cell holds one."""
    from msg_adapters import pointcloud2_to_features

    pts = p.predictor.to_grid(pointcloud2_to_features(msg).features)
    h = pts[:, 2] - p.predictor.mount_ground_z
    ij = p.grid.point_to_cell(pts[p.grid.in_bounds(pts) & (h >= 0.25) & (h < 2.0)])
    cells = np.zeros(p.grid.bev_shape, bool)
    cells[ij[:, 0], ij[:, 1]] = True
    cells &= result.visible
    return float((result.obstacle_grid[cells] < 25).mean()) if cells.any() else None


def test_sparse_and_dense_simulated_scans_keep_returns_and_occupancy_3d_small(bundled, tmp_path):
    from msg_adapters import numpy_to_pointcloud2, read_points
    from rolls_core.data.bags import topic_messages
    from simdata import make_sim_bag

    p, c = _pipeline(bundled)
    rng = np.random.default_rng(0)
    voxels = int(np.prod(p.grid.shape))
    free = {"sparse": [], "dense": []}
    occ3d = []
    for _, msg in topic_messages(make_sim_bag(tmp_path, frames=4, seed=1), "/radar/points"):
        pts = read_points(msg)
        # the TI's density and field of view: 40 returns within +-60 deg azimuth
        ahead = np.flatnonzero(np.abs(np.degrees(np.arctan2(pts["y"], pts["x"]))) <= 60.0)
        sparse = numpy_to_pointcloud2(pts[rng.choice(ahead, 40, replace=False)], msg.header, classes=c)
        for kind, cloud in (("sparse", sparse), ("dense", msg)):
            out = p.process(cloud)
            share = _returns_published_free(p, cloud, out.result)
            if share is not None:
                free[kind].append(share)
            occ3d.append(out.messages[OCCUPANCY_3D_TOPIC].width / voxels)
    print(f"median share of radar-return cells published free: sparse {np.median(free['sparse']):.3f} "
          f"({len(free['sparse'])} scans), dense {np.median(free['dense']):.3f}; /rolls/occupancy_3d: at most "
          f"{max(occ3d):.3f} of the {voxels} voxels per message")
    assert len(free["sparse"]) >= 4 and len(free["dense"]) >= 4
    assert np.median(free["sparse"]) <= 0.5 and np.median(free["dense"]) <= 0.5
    assert 0 < max(occ3d) <= 0.2


def _rising_street(rise_per_m: float = 0.08, start_m: float = 5.0):
    """A ground-aligned grid's street whose road rises ``rise_per_m`` beyond x = ``start_m`` (every
    voxel whose centre lies under the road occupied, as the model marks the solid under a surface)
    and a 1.6 m car standing on it at x 10..14.5 m, |y| < 1 m: ``(grid, occupancy, road z [X, Y], car [X, Y])``."""
    grid = GridSpec()
    cx, cy, cz = grid.axis_centers(0), grid.axis_centers(1), grid.axis_centers(2)
    road = np.maximum(0.0, rise_per_m * (cx - start_m))[:, None] * np.ones((1, grid.shape[1]))
    occ = np.full(grid.shape, 0.02, np.float32)
    occ[cz[None, None, :] < road[:, :, None]] = 0.9
    occ[:, :, 0] = 0.9  # layer 0 [-0.2, 0.2): the ground under z = 0
    car = ((cx[:, None] > 10) & (cx[:, None] < 14.5)) & (np.abs(cy)[None, :] < 1)
    on_car = car[:, :, None] & (cz[None, None, :] > road[:, :, None]) & (cz[None, None, :] < road[:, :, None] + 1.6)
    occ[on_car] = 0.9
    return grid, occ, road, car


def test_a_terrain_following_band_calls_a_rising_road_free_and_keeps_the_car_on_it():
    grid, occ, road, car = _rising_street()
    vis = np.ones(grid.bev_shape, bool)
    radar = (3.6, 0.15)
    plane, ground = obstacle_band(grid, ObstacleConfig(), occ, vis, 0.0, radar_xy=radar)
    assert ground == 0.0
    # over the flat plane, the road rising 0.08 per metre beyond x = 5 m reaches the band (0.25 m) from
    # x ~ 8 m on: every column beyond is an obstacle to Nav2
    far = grid.axis_centers(0) > 12.0
    assert (plane[far] >= 65).all()
    terrain, g = obstacle_band(grid, ObstacleConfig(ground_estimate="terrain"), occ, vis, 0.0, radar_xy=radar)
    assert g.shape == grid.bev_shape
    assert (terrain[car] >= 65).all() and (terrain[~car] < 25).all()  # the car and nothing else
    # the ground follows the road within a voxel; the car's columns take the road's height around them
    assert np.abs(g - road).max() <= grid.voxel_size[2] + 1e-9
    assert np.abs(g[car] - road[car]).max() <= grid.voxel_size[2] + 1e-9
    # a return 1 m above the risen road is floored, one on its surface is not
    x = 40.2
    i, j = int(x / 0.4), 64
    returns = np.array([[x, 0.2, road[i, j] + 1.0, 10, 0], [x + 2.0, 0.2, road[i + 5, j] + 0.05, 10, 0]])
    floored, _ = obstacle_band(grid, ObstacleConfig(ground_estimate="terrain"), occ, vis, 0.0, returns, radar)
    assert floored[i, j] == 65 and floored[i + 5, j] < 25


def test_on_flat_ground_the_terrain_band_is_the_mounting_grounds():
    grid, occ, _, car = _rising_street(rise_per_m=0.0)
    vis = np.ones(grid.bev_shape, bool)
    vis[:, :10] = False
    returns = np.array([[20.2, 0.2, 0.3, 10, 0], [22.2, 0.2, 0.1, 10, 0], [24.2, 0.2, 1.9, 10, 0]])
    plane, _ = obstacle_band(grid, ObstacleConfig(), occ, vis, 0.0, returns, (3.6, 0.15))
    terrain, g = obstacle_band(grid, ObstacleConfig(ground_estimate="terrain"), occ, vis, 0.0, returns, (3.6, 0.15))
    assert np.array_equal(plane, terrain) and (terrain[car] == 90).all() and (terrain == 65).sum() == 2
    assert np.abs(g[vis & ~car]).max() == 0.0 and g[car].max() <= 0.5 * 3 * 0.4  # 3 cells from the road at most


def test_a_wide_blob_near_the_radar_is_not_taken_for_rising_ground():
    """Columns too high for a road rising terrain_slope per metre from the radar are dropped as ground
    candidates, and the cone from the road around it rises slowly: a 20 m wide wall 6..14 m ahead,
    with no road cell in it, stays an obstacle in every column."""
    grid, occ, _, _ = _rising_street(rise_per_m=0.0)
    cx, cy = grid.axis_centers(0), grid.axis_centers(1)
    wall = ((cx[:, None] > 6) & (cx[:, None] < 14)) & (np.abs(cy)[None, :] < 10)
    occ[wall] = 0.9  # solid from the ground to the grid's top
    vis = np.ones(grid.bev_shape, bool)
    terrain, g = obstacle_band(grid, ObstacleConfig(ground_estimate="terrain"), occ, vis, 0.0, radar_xy=(3.6, 0.15))
    assert (terrain[wall] == 90).all()
    # with the street's car just behind it, at most 12 cells (4.8 m) from the road: rising 0.2 per
    # metre from the road, 0.96 m at the most
    assert g[wall].max() <= 0.2 * 4.8 + 1e-9


def test_terrain_settings_are_checked():
    with pytest.raises(RollsError, match="terrain_slope"):
        ObstacleConfig(ground_estimate="terrain", terrain_slope=-0.1).validate()
    with pytest.raises(RollsError, match="ground_estimate"):
        ObstacleConfig(ground_estimate="hills").validate()


def test_the_node_stands_its_band_on_the_terrain_when_asked(bundled):
    """obstacle.ground_estimate terrain through the node's pipeline: the grid, a per-column ground
    in the result, and /diagnostics counting the scans that stood on it."""
    from msg_adapters import occupancy_grid_to_numpy

    rows = [(8.0 + 0.5 * i, -3.0 + 0.3 * i, 0.5, 15, 0) for i in range(20)]
    flat, c = _pipeline(bundled)
    terrain, _ = _pipeline(bundled, {"obstacle.ground_estimate": "terrain", "obstacle.terrain_slope": 0.3})
    assert terrain.predictor.obstacle.terrain_slope == 0.3
    a, b = flat.process(_cloud(c, rows)), terrain.process(_cloud(c, rows))
    assert a.result.ground_source == "mount" and a.result.ground_map is None
    assert b.result.ground_source == "terrain" and b.result.ground_map.shape == (128, 128)
    assert b.result.ground_z == a.result.ground_z == 0.0
    grid = occupancy_grid_to_numpy(b.messages[OCCUPANCY_TOPIC]).grid
    vis = b.result.visible  # published in the field of view, but for the points' shadow
    assert (grid[~vis] == -1).all() and (grid[vis] >= 0).mean() > 0.6
    status = {kv.key: kv.value for kv in terrain.diagnostics((8, 0)).status[0].values}
    assert status["ground_from_terrain"] == "1"


def test_low_narrow_obstacles_stay_obstacles_over_the_terrain():
    """A 0.5 m box one cell wide, and one two cells wide, on a flat road: only one voxel above the
    road, yet too narrow to be a step of rising ground: both stay obstacles, as over the plane."""
    grid, occ, _, _ = _rising_street(rise_per_m=0.0)
    cz = grid.axis_centers(2)
    low = (cz > 0.2) & (cz < 0.6)  # layer 1 [0.2, 0.6): up to 0.6 m above the road
    occ[50, 40, low] = 0.9
    occ[60:62, 40:42, low] = 0.9
    vis = np.ones(grid.bev_shape, bool)
    plane, _ = obstacle_band(grid, ObstacleConfig(), occ, vis, 0.0, radar_xy=(3.6, 0.15))
    terrain, _ = obstacle_band(grid, ObstacleConfig(ground_estimate="terrain"), occ, vis, 0.0, radar_xy=(3.6, 0.15))
    for cells in ((50, 40), (slice(60, 62), slice(40, 42))):
        assert (plane[cells] == 90).all() and (terrain[cells] == 90).all()


def _open_road(p=0.15):
    grid = GridSpec()  # ground-aligned: layer 0 [-0.2, 0.2) holds the road, the band is layers 1..5
    occ = np.full(grid.shape, p, np.float32)
    occ[:, :, 0] = 0.9
    return grid, occ


def test_an_obstacle_hides_what_lies_behind_it_from_the_radar():
    """A wall 3.2 m wide 12.4 m ahead of the radar at (3.6, 0.15) over a road published 15: the
    cells behind it, inside its wedge, are unknown (-1), not free; beside it and in front of it
    the road stays free; behind it a second obstacle stays an obstacle, an undecided cell stays
    undecided and a cell the model is sure of (5, below occlusion_keep_free) stays free;
    ``occlusion: off`` and a call without the radar's position publish the model's values."""
    grid, occ = _open_road()
    occ[40, 60:68, 1:4] = 0.9  # x [16, 16.4), y [-1.6, 1.6), 0.2 .. 1.4 m up
    occ[60, 64, 2] = 0.8  # an obstacle at x 24.2 m behind the wall
    occ[50, 64, 2] = 0.4  # undecided behind the wall
    occ[55, 63, 1:] = 0.05  # free and sure, behind the wall
    vis = np.ones(grid.bev_shape, bool)
    radar = (3.6, 0.15)
    g, _ = obstacle_band(grid, ObstacleConfig(), occ, vis, 0.0, radar_xy=radar)
    assert (g[40, 60:68] == 90).all()  # the wall
    assert g[41, 64] == -1 and g[45, 64] == -1 and g[127, 64] == -1  # behind it: the whole ray
    assert g[60, 64] == 80 and g[50, 64] == 40 and g[55, 63] == 5
    assert (g[:40, 64] == 15).all() and (g[:, 90] == 15).all() and (g[41:, 20] == 15).all()  # in front, beside
    hidden = np.argwhere(g == -1)
    assert hidden[:, 0].min() == 41 and len(hidden) > 500
    # inside the wedge: each hidden cell's ray meets the wall's face between the wall's ends
    c = grid.cell_to_center(hidden)
    t = (16.0 - radar[0]) / (c[:, 0] - radar[0])
    y_at_wall = radar[1] + t * (c[:, 1] - radar[1])
    assert (np.abs(y_at_wall) < 1.6 + 0.4).all()  # within a cell of the wall's ends
    off, _ = obstacle_band(grid, ObstacleConfig(occlusion="off"), occ, vis, 0.0, radar_xy=radar)
    plain, _ = obstacle_band(grid, ObstacleConfig(), occ, vis, 0.0)
    assert (off == plain).all() and (off[41:, 64] >= 0).all() and off[45, 64] == 15
    assert ((off == g) | (g == -1)).all()  # the shadow changes only free cells, to unknown
    every, _ = obstacle_band(grid, ObstacleConfig(occlusion_keep_free=0), occ, vis, 0.0, radar_xy=radar)
    assert every[55, 63] == -1 and ((every == g) | (every == -1)).all()
    for bad in ({"occlusion": "maybe"}, {"occlusion_keep_free": 26}, {"occlusion_keep_free": -1}):
        with pytest.raises(RollsError, match="occlusion"):
            ObstacleConfig(**bad).validate()


def test_a_lone_return_casts_no_shadow_and_a_row_of_returns_does():
    grid, occ = _open_road()
    vis = np.ones(grid.bev_shape, bool)
    radar = (3.6, 0.15)
    lone = np.array([[30.2, -10.2, 0.8, 10, 0]], np.float32)  # cell (75, 38), 0.8 m up: clutter, a pole
    g, _ = obstacle_band(grid, ObstacleConfig(), occ, vis, 0.0, lone, radar_xy=radar)
    assert g[75, 38] == 65 and (g[vis] >= 0).all()
    row = np.array([[30.2, -10.2 + 0.4 * i, 0.8, 10, 0] for i in range(-2, 3)], np.float32)  # cells (75, 36..40)
    g, _ = obstacle_band(grid, ObstacleConfig(), occ, vis, 0.0, row, radar_xy=radar)
    assert (g[75, 36:41] == 65).all()
    hidden = np.argwhere(g == -1)
    assert len(hidden) > 50 and (hidden[:, 0] > 75).all()
    far = grid.cell_to_center(hidden)  # all inside the row's wedge seen from the radar
    bearing = np.degrees(np.arctan2(far[:, 1] - radar[1], far[:, 0] - radar[0]))
    edges = np.degrees(np.arctan2(np.array([-11.2, -9.2]) - radar[1], 30.2 - radar[0]))
    assert (bearing > edges[0] - 1.0).all() and (bearing < edges[1] + 1.0).all()
    assert g[74, 38] == 15  # nearer the radar: free


def test_solid_cells_by_hand():
    from rolls_core.inference import solid_cells

    c = np.zeros((6, 6), bool)
    c[1, 1] = True  # alone
    c[3, 1:5] = True  # a row: its ends have one neighbour, its inner cells two
    assert np.argwhere(solid_cells(c)).tolist() == [[3, 2], [3, 3]]
    assert np.argwhere(solid_cells(c, 1)).tolist() == [[3, 1], [3, 2], [3, 3], [3, 4]]
    assert solid_cells(c, 0).sum() == 5


def test_the_shadow_matches_a_finely_sampled_line_of_sight():
    """RadarShadow against a brute-force ray march (1 cm steps) from the radar to every cell centre,
    for three blocking cells and a field of view: the two disagree only at the wedges' edges."""
    from rolls_core.inference import FovConfig, RadarShadow, visible_cells

    grid = GridSpec()
    radar = (3.6, 0.15)
    vis = visible_cells(grid, FovConfig(), (*radar, 0.7), (0.0, 0.0, 0.0))
    blocking = np.zeros(grid.bev_shape, bool)
    blocking[[20, 60, 100], [64, 30, 100]] = True
    fast = RadarShadow(grid, radar, vis).hidden(blocking)
    cells = np.argwhere(vis)
    centre = grid.cell_to_center(cells)
    exact = np.zeros(grid.bev_shape, bool)
    for b in np.argwhere(blocking):
        lo = np.array([grid.x_range[0], grid.y_range[0]]) + b * 0.4
        d = centre - radar
        dist = np.hypot(d[:, 0], d[:, 1])
        s = np.arange(0.0, 1.0, 0.0005)[None, :]
        px, py = radar[0] + s * d[:, :1], radar[1] + s * d[:, 1:]
        inside = (px >= lo[0]) & (px < lo[0] + 0.4) & (py >= lo[1]) & (py < lo[1] + 0.4)
        inside &= (s * dist[:, None]) <= dist[:, None] - 0.3  # the margin before the centre
        hit = inside.any(axis=1)
        exact[cells[hit, 0], cells[hit, 1]] = True
    assert not (fast & ~vis).any()
    either = (fast | exact).sum()
    # measured: 743 cells against 785, all 42 differing cells the exact march's (a ray grazing a
    # blocking cell's corner): the polar rays hide a little less, never more
    assert exact.sum() > 200 and (fast ^ exact).sum() <= 0.07 * either and (fast & ~exact).sum() <= 0.01 * either


def test_the_occlusion_parameters_reach_the_predictor(bundled):
    ob = _pipeline(bundled)[0].predictor.obstacle
    assert (ob.occlusion, ob.occlusion_keep_free) == ("unknown", 8)  # the defaults
    ob = _pipeline(bundled, {"obstacle.occlusion": "off", "obstacle.occlusion_keep_free": 0})[0].predictor.obstacle
    assert (ob.occlusion, ob.occlusion_keep_free) == ("off", 0)
    with pytest.raises(RollsError, match="obstacle.occlusion"):
        NodeConfig().replace({"obstacle.occlusion": "hidden"})
    with pytest.raises(RollsError, match="obstacle.occlusion_keep_free"):
        NodeConfig().replace({"obstacle.occlusion_keep_free": 30})


def test_diagnostics_report_the_share_of_the_view_in_the_shadow(bundled):
    """A wall of returns 12 m ahead, 0.8 m up: the cells behind it are -1 and /diagnostics says how
    many of the visible cells were; with obstacle.occlusion off none are."""
    rows = [(12.0, -3.0 + 0.2 * i, 0.1, 15, 0) for i in range(31)]  # radar frame: y -3 .. 3 m
    shares = {}
    for occlusion in ("unknown", "off"):
        p, c = _pipeline(bundled, {"obstacle.occlusion": occlusion})
        out = p.process(_cloud(c, rows))
        g, vis = out.result.obstacle_grid, out.result.visible
        values = {kv.key: kv.value for kv in p.diagnostics((8, 0)).status[0].values}
        assert int(values["cells_visible"]) == int(vis.sum())
        assert int(values["cells_in_shadow"]) == int(((g == -1) & vis).sum())
        shares[occlusion] = float(values["shadow_share"])
    assert shares["off"] == 0.0 and 0.01 < shares["unknown"] < 0.5


def test_the_shadow_with_no_visible_cell_and_a_radar_off_the_grid():
    from rolls_core.inference import RadarShadow

    grid, occ = _open_road()
    occ[40, 60:68, 1:4] = 0.9
    none = np.zeros(grid.bev_shape, bool)
    g, _ = obstacle_band(grid, ObstacleConfig(), occ, none, 0.0, radar_xy=(3.6, 0.15))
    assert (g == -1).all()
    assert not RadarShadow(grid, (3.6, 0.15), none).hidden(np.ones(grid.bev_shape, bool)).any()
    # a radar 5 m behind the grid's edge: the wall still hides the cells behind it, the rest is free
    g, _ = obstacle_band(grid, ObstacleConfig(), occ, np.ones(grid.bev_shape, bool), 0.0, radar_xy=(-5.0, 0.0))
    assert g[45, 64] == -1 and g[30, 64] == 15 and g[45, 100] == 15
