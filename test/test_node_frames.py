"""The grid in the ground-aligned base frame: the radar's mounting pose in base_footprint, what a
Nav2-style consumer reads from /rolls/occupancy, mountings refused at start, legacy sensor-frame
grids converted, and a sparse radar that never moves the band out of the grid."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from msg_adapters import numpy_to_pointcloud2, rosbags_classes, rosbags_diagnostic_classes
from rolls_core import checkpoint
from rolls_core.errors import RollsError
from rolls_core.geometry import from_xyz_rpy, invert, transform_points
from rolls_core.grid import GridSpec
from rolls_core.inference import DEFAULT_RADAR_MOUNT, Predictor, grid_pose_in_base, radar_mount
from rolls_core.inference import ObstacleConfig, radar_shadow
from rolls_core.model import ModelConfig, RollsNet
from rolls_ros.params import NodeConfig
from rolls_ros.pipeline import OccupancyPipeline
from rolls_ros.predictor import load_predictor
from rolls_ros.topics import OCCUPANCY_TOPIC
from test_node_support import RADAR_DTYPE, SIM_LIDAR_IN_BASE, SIM_LIDAR_PARAMS

SMALL = ModelConfig(point_channels=(8, 8), plane_channels=8, backbone_channels=(8, 8), tpv_channels=8, occ_hidden=(8,))
# a legacy LiDAR-frame grid whose voxels are exactly those of the default base-frame grid: the
# LiDAR 1.2 m ahead of and 2.0 m above base_footprint, not rotated
LIDAR_AT = {"xyz": [1.2, 0.0, 2.0], "rpy": [0.0, 0.0, 0.0]}
LEGACY = GridSpec(x_range=(-1.2, 50.0), y_range=(-25.6, 25.6), z_range=(-2.4, 3.6), frame_id="lidar",
                  ground_aligned=False)


def free_checkpoint(path, grid=GridSpec(), inference=None):
    """A random-weights model whose occupancy output is pushed to about 0 everywhere (bias -30): its
    obstacle grid is 0 in view except where the radar-return floor marks a cell (65)."""
    torch.manual_seed(0)
    net = RollsNet(SMALL, grid).eval()
    with torch.no_grad():
        net.occ_head.rest[-1].bias.fill_(-30.0)
    return checkpoint.save(path, net, stage="stage1", model_id="free-test", inference=inference)


def wall_in_radar_frame(x: float, mount=DEFAULT_RADAR_MOUNT) -> np.ndarray:
    """``[N]`` RADAR_DTYPE: a wall at base-frame x = ``x`` m, y -1.0 .. 1.0, 0.5 .. 1.5 m above the
    ground (points every 0.1 m), expressed in the frame of a radar mounted at ``mount``."""
    y, z = np.meshgrid(np.arange(-1.0, 1.001, 0.1), np.arange(0.5, 1.501, 0.1), indexing="ij")
    base = np.stack([np.full(y.size, x), y.ravel(), z.ravel()], axis=1)
    t_base_radar = from_xyz_rpy([*mount[0], *mount[1]])
    radar = transform_points(base, invert(t_base_radar))
    pts = np.zeros(len(radar), RADAR_DTYPE)
    pts["x"], pts["y"], pts["z"], pts["power"] = radar[:, 0], radar[:, 1], radar[:, 2], 10.0
    return pts


def _pipeline(predictor, values=None):
    c = rosbags_classes()
    return OccupancyPipeline(predictor, NodeConfig().replace(values or {}), c,
                             rosbags_diagnostic_classes(c.typestore)), c


def test_a_nav2_consumer_finds_the_wall_where_it_stands(tmp_path):
    from msg_adapters import occupancy_grid_to_numpy

    pred = Predictor.from_checkpoint(free_checkpoint(tmp_path / "m.pt"), threads=1)
    p, c = _pipeline(pred)  # the node's defaults: the simulator's radar mount in base_footprint
    wall = wall_in_radar_frame(10.2)
    msg = p.process(numpy_to_pointcloud2(wall, c.header("radar", (3, 0)), classes=c)).messages[OCCUPANCY_TOPIC]
    # what a costmap reads: the frame, the origin of cell (0, 0), the resolution, row-major data
    assert msg.header.frame_id == "base_footprint"
    ox, oy, res, w = msg.info.origin.position.x, msg.info.origin.position.y, msg.info.resolution, msg.info.width
    data = np.asarray(msg.data, np.int8)
    i = math.floor((10.2 - ox) / res)  # (10.2 - 0) / 0.4 = 25.5 -> 25
    js = [math.floor((y - oy) / res) for y in np.arange(-0.9, 0.91, 0.2)]  # y -0.9 .. 0.9: rows 61 .. 66
    assert i == 25 and js[0] == 61 and js[-1] == 66
    assert all(data[j * w + i] >= 65 for j in js)  # the return floor: occupied to Nav2
    marked = np.flatnonzero(data >= 50)
    assert set(marked % w) == {25} and set(marked // w) <= set(range(61, 67))  # nowhere else
    assert (occupancy_grid_to_numpy(msg).grid[:, 60] <= 1).sum() > 0  # beside the wall: free


@pytest.mark.parametrize("xyz, why", [([3.6, 0.15, 0.0], "on or below the ground"),
                                      ([3.6, 0.15, -0.2], "on or below the ground"),
                                      ([-0.5, 0.0, 0.7], "lies outside the grid"),
                                      ([3.6, 30.0, 0.7], "lies outside the grid"),
                                      ([3.6, 0.0, 6.0], "lies outside the grid")])
def test_a_radar_below_the_ground_or_outside_the_grid_is_refused_at_start(tmp_path, xyz, why):
    cfg = NodeConfig().replace({"checkpoint": str(free_checkpoint(tmp_path / "m.pt")), "radar_to_grid.xyz": xyz})
    with pytest.raises(RollsError, match=f"radar pose: .*{why}"):
        load_predictor(cfg)
    pred = Predictor.from_checkpoint(cfg["checkpoint"], threads=1)  # started elsewhere: the pipeline refuses it
    with pytest.raises(RollsError, match=why):
        _pipeline(pred, {"radar_to_grid.xyz": xyz})


def test_the_ground_of_a_ground_aligned_grid_is_z_zero(tmp_path):
    pred = Predictor.from_checkpoint(free_checkpoint(tmp_path / "m.pt"), threads=1)
    assert pred.mount_ground_z == 0.0 and pred.radar_pose.xyz.tolist() == [3.6, 0.15, 0.7]
    occ = np.zeros(pred.grid.shape, np.float32)
    occ[:, :, 10:] = 0.9  # all occupied 3.6 m up: a per-frame estimate would put the ground there
    from rolls_core.inference import obstacle_band

    grid, ground = obstacle_band(pred.grid, pred.obstacle, occ, pred.visible, pred.mount_ground_z)
    assert ground == 0.0 and (grid[pred.visible] == 0).all()  # the band 0.25 .. 2.0 m: layers 1 .. 5
    _, ground = obstacle_band(pred.grid, ObstacleConfig(ground_estimate="on"), occ, pred.visible, 0.0)
    assert ground == 0.0  # an estimate 3.6 m off the mounting ground is refused even when asked for


def test_a_legacy_grid_converts_the_base_frame_mount():
    # the bundled model's frame: the simulator's LiDAR. Its old LiDAR-frame radar pose, by hand
    # from the two mounts (inv(T_base_lidar) T_base_radar), was shipped as these numbers:
    bundled = GridSpec(z_range=(-3.0, 3.0), frame_id="lidar", ground_aligned=False)
    t = grid_pose_in_base(bundled, None, SIM_LIDAR_IN_BASE)
    pose, ground = radar_mount(bundled, ObstacleConfig(), t, *DEFAULT_RADAR_MOUNT)
    np.testing.assert_allclose(pose.xyz, [2.521828, 0.168506, -1.098631], atol=1e-6)
    np.testing.assert_allclose(pose.rpy, [-0.012735, -0.046946, 0.024782], atol=1e-6)
    assert ground == pytest.approx(-1.098631 - 0.7, abs=1e-3)  # 0.7 m under the radar, the LiDAR tilted 1.3 deg
    # untilted: exactly the LiDAR's 2.0 m height below the LiDAR's origin
    pose, ground = radar_mount(LEGACY, ObstacleConfig(), grid_pose_in_base(LEGACY, LIDAR_AT), (3.6, 0.0, 0.8), (0, 0, 0))
    assert pose.xyz.tolist() == pytest.approx([2.4, 0.0, -1.2]) and ground == pytest.approx(-2.0)


def test_a_legacy_grid_needs_its_pose_in_the_base_frame(tmp_path):
    path = free_checkpoint(tmp_path / "old.pt", LEGACY)
    pred = Predictor.from_checkpoint(path, threads=1)  # loads; no radar pose until its frame is known
    with pytest.raises(RollsError, match=r"legacy sensor frame 'lidar' .* set legacy\.grid_in_base\.xyz and \.rpy"):
        pred.set_radar_pose(*DEFAULT_RADAR_MOUNT)
    with pytest.raises(RollsError, match="legacy.grid_in_base"):
        pred.predict(np.zeros((0, 5), np.float32))
    with pytest.raises(RollsError, match="legacy.grid_in_base"):
        load_predictor(NodeConfig().replace({"checkpoint": str(path)}))  # the node refuses to start
    # the checkpoint's own record is used; a parameter that disagrees with it is refused
    recorded = free_checkpoint(tmp_path / "rec.pt", LEGACY, inference={"grid_in_base": LIDAR_AT})
    assert Predictor.from_checkpoint(recorded, threads=1).mount_ground_z == pytest.approx(-2.0)
    with pytest.raises(RollsError, match="legacy.grid_in_base .* differs from the checkpoint"):
        load_predictor(NodeConfig().replace({"checkpoint": str(recorded), **SIM_LIDAR_PARAMS}))
    with pytest.raises(RollsError, match="set both or neither"):
        load_predictor(NodeConfig().replace({"checkpoint": str(path), "legacy.grid_in_base.xyz": [1.2, 0.0, 2.0]}))


def test_a_legacy_grid_and_a_ground_aligned_grid_mark_the_same_base_frame_cells(tmp_path):
    base = Predictor.from_checkpoint(free_checkpoint(tmp_path / "base.pt"), threads=1)
    legacy = Predictor.from_checkpoint(free_checkpoint(tmp_path / "old.pt", LEGACY), threads=1, grid_in_base=LIDAR_AT)
    c = rosbags_classes()
    rng = np.random.default_rng(4)
    cloud = np.concatenate([wall_in_radar_frame(x) for x in (8.2, 15.0, 30.6)])
    cloud = cloud[rng.permutation(len(cloud))[:300]]
    out = {}
    for name, pred in (("base", base), ("legacy", legacy)):
        p, _ = _pipeline(pred)
        out[name] = p.process(numpy_to_pointcloud2(cloud, c.header("radar", (1, 0)), classes=c)).result
    # cell (i, j) of the two grids is the same base-frame square (LEGACY's x starts 1.2 m behind the LiDAR)
    assert out["legacy"].ground_z == pytest.approx(-2.0) and out["base"].ground_z == 0.0
    np.testing.assert_array_equal(out["legacy"].visible, out["base"].visible)
    np.testing.assert_array_equal(out["legacy"].obstacle_grid >= 50, out["base"].obstacle_grid >= 50)
    assert (out["base"].obstacle_grid >= 50).sum() >= 10  # the walls' cells, not a vacuous match


def test_a_sparse_radar_never_puts_the_band_outside_the_grid(tmp_path):
    """Replay of sparse TI-like scans (40 returns within +-60 deg) of a simulated bag through the
    pipeline `rolls replay` runs: the bundled legacy model may take its per-frame ground estimate,
    never further than max_ground_deviation from the mounting ground, and its band stays inside
    the grid; a ground-aligned model's band stands on z = 0."""
    from msg_adapters import read_points
    from rolls_core.data.bags import topic_messages
    from simdata import make_sim_bag

    rng = np.random.default_rng(0)
    models = {"bundled": Predictor(checkpoint.load(None), threads=1, grid_in_base=SIM_LIDAR_IN_BASE),
              "base": Predictor.from_checkpoint(free_checkpoint(tmp_path / "m.pt"), threads=1)}
    pipes = {k: _pipeline(v) for k, v in models.items()}
    grounds = {k: [] for k in models}
    for _, msg in topic_messages(make_sim_bag(tmp_path, frames=4, seed=1), "/radar/points"):
        pts = read_points(msg)
        ahead = np.flatnonzero(np.abs(np.degrees(np.arctan2(pts["y"], pts["x"]))) <= 60.0)
        for k, (p, c) in pipes.items():
            sparse = numpy_to_pointcloud2(pts[rng.choice(ahead, 40, replace=False)], msg.header, classes=c)
            r = p.process(sparse).result
            lo, hi = p.predictor.obstacle.band_z(r.ground_z)
            z0, z1 = p.grid.z_range
            assert z0 < hi and lo < z1 and abs(r.ground_z - p.predictor.mount_ground_z) <= 0.4 + 1e-9
            g = r.obstacle_grid  # in view: unknown only in the shadow of a published obstacle
            shadow = radar_shadow(p.grid, p.predictor.radar_pose.xyz[:2], r.visible).hidden(g >= 65)
            assert ((g >= 0) | shadow)[r.visible].all() and (g[r.visible] >= 0).mean() > 0.5
            grounds[k].append(r.ground_z)
    assert len(grounds["base"]) >= 4 and set(grounds["base"]) == {0.0}


def test_the_precision_parameter_reaches_the_predictor(tmp_path):
    path = free_checkpoint(tmp_path / "m.pt", GridSpec())
    assert load_predictor(NodeConfig().replace({"checkpoint": str(path)})).precision == "fp32"  # the default
    assert load_predictor(NodeConfig().replace({"checkpoint": str(path), "precision": "bf16"})).precision == "bf16"
    with pytest.raises(RollsError, match="precision"):
        NodeConfig().replace({"precision": "fp16"})
