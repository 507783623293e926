"""Training data in the ground-aligned base frame: labels that do not depend on where the LiDAR
sits, the ground-plane fit of a bag without a base frame, the legacy LiDAR-frame grid, and the
simulator's mount heights."""
import json

import numpy as np
import pytest

from rolls_core.cli import main
from rolls_core.config import from_dict
from rolls_core.data import LabelsConfig
from rolls_core.data.bags import iter_paired_scans, topic_messages
from rolls_core.data.cache import read_bag_frames
from rolls_core.data.ground import fit_ground
from rolls_core.errors import RollsError
from rolls_core.grid import GridSpec
from rolls_core.labels import height_map
from rolls_core.sim import Extrinsic, simulate_bag
from rolls_core.sim.ego import Rigid
from simdata import small_config

LEGACY = {"frame_id": "lidar", "ground_aligned": False, "z_range": [-3.0, 3.0]}


def sim_bag(path, lidar_z=1.85, frames=2):
    cfg = small_config(frames=frames)
    cfg.lidar_extrinsic = Extrinsic((1.1, 0.0, lidar_z), cfg.lidar_extrinsic.rpy_deg)
    simulate_bag(cfg, path, progress=False)
    return path


def rewrite_tf_static(src, dst, transforms):
    """A copy of rosbag2 ``src`` whose /tf_static holds only ``transforms``: ``[(parent, child, Rigid)]``."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    from rolls_core.geometry import quaternion_from_matrix

    ts = get_typestore(Stores.ROS2_JAZZY)
    t = ts.types
    with AnyReader([src]) as reader, Writer(dst, version=9) as writer:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=ts) for c in reader.connections}
        for conn, stamp, raw in reader.messages():
            if conn.topic == "/tf_static":
                items = []
                for parent, child, pose in transforms:
                    x, y, z, w = quaternion_from_matrix(pose.rot)
                    items.append(t["geometry_msgs/msg/TransformStamped"](
                        header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=0, nanosec=0),
                                                        frame_id=parent),
                        child_frame_id=child, transform=t["geometry_msgs/msg/Transform"](
                            translation=t["geometry_msgs/msg/Vector3"](x=pose.trans[0], y=pose.trans[1], z=pose.trans[2]),
                            rotation=t["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))))
                raw = ts.serialize_cdr(t["tf2_msgs/msg/TFMessage"](transforms=items), conn.msgtype)
            writer.write(conns[conn.id], stamp, raw)
    return dst


def frames_of(bag, grid=None):
    cfg = from_dict(LabelsConfig, {"grid": grid or {}, "queries": {"num_queries": 4096}})
    bf = read_bag_frames(bag, "same", cfg)  # one stem: the same per-frame draws
    return list(bf.frames), bf.report, cfg.grid


def test_labels_in_the_base_frame_do_not_depend_on_the_lidar_height(tmp_path):
    """One world and one radar mount, the LiDAR at 1.85 m and at 1.2 m: the base-frame labels agree."""
    high, rep_h, grid = frames_of(sim_bag(tmp_path / "high", 1.85))
    low, rep_l, _ = frames_of(sim_bag(tmp_path / "low", 1.2))
    assert len(high) == len(low) >= 2
    np.testing.assert_allclose(rep_h["grid_frame"]["T_grid_lidar"][2][3], 1.85)
    np.testing.assert_allclose(rep_l["grid_frame"]["T_grid_lidar"][2][3], 1.2)
    vz = grid.voxel_size[2]
    for a, b in zip(high, low):
        np.testing.assert_allclose(a["lidar_origin"], [1.1, 0.0, 1.85], atol=1e-6)
        np.testing.assert_allclose(b["lidar_origin"], [1.1, 0.0, 1.2], atol=1e-6)
        np.testing.assert_array_equal(a["radar"], b["radar"])  # the same radar, the same frame
        # height maps (metres above the ground) over the cells both saw
        both = a["height_valid"] & b["height_valid"]
        assert both.sum() > 300
        assert np.median(np.abs(a["height_map"] - b["height_map"])[both]) <= vz
        # the ground reads 0 m in both, wherever the LiDAR was
        for f in (a, b):
            ground = f["queries"][f["query_labels"] == 1]
            assert np.median(ground[:, 2]) == pytest.approx(0.0, abs=0.3)
        # occupied queries above the ground lie within one voxel of the other LiDAR's surface
        for f, other in ((a, b), (b, a)):
            surface = np.zeros(grid.shape, bool)
            idx = grid.point_to_index(other["lidar"].astype(np.float32))
            surface[tuple(idx.T)] = True
            near = surface.copy()  # one voxel of dilation (26-neighbourhood)
            for axis in range(3):
                near = near | np.roll(near, 1, axis) | np.roll(near, -1, axis)
            occ = f["queries"][(f["query_labels"] == 1) & (f["queries"][:, 2] >= 2 * vz)]
            assert len(occ) > 200
            qi = np.minimum(grid.point_to_index(occ), np.array(grid.shape) - 1)
            share = near[tuple(qi.T)].mean()
            assert share >= 0.9, share


def test_rolls_labels_fits_the_ground_of_a_bag_without_a_base_frame(tmp_path, capsys):
    """Only radar -> LiDAR in /tf_static: the ground-plane fit finds the LiDAR 1.85 m above the ground."""
    from rolls_core.sim import SimConfig

    sim = SimConfig()
    lidar, radar = Rigid.from_extrinsic(sim.lidar_extrinsic), Rigid.from_extrinsic(sim.radar_extrinsic)
    bag = rewrite_tf_static(sim_bag(tmp_path / "full"), tmp_path / "bare", [("lidar", "radar", lidar.inverse() @ radar)])
    assert main(["labels", "--bag", str(bag), "--out", str(tmp_path / "cache"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    (rep,) = json.loads((tmp_path / "cache" / "manifest.json").read_text())["bags"]
    fit = rep["ground_fit"]
    assert rep["grid_frame"]["source"] == "ground_fit" and fit["scans"] == 2
    assert fit["height"] == pytest.approx(1.85, abs=0.1) and fit["inlier_share"] > 0.5
    assert "ground-plane fit of 2 LiDAR scan(s): LiDAR 1.8" in out
    # the fitted normal is the LiDAR frame's view of the true up (the mount's 0.4 / 1.2 degree tilt)
    assert np.degrees(np.arccos(np.dot(fit["normal"], lidar.rot.T[:, 2]))) < 0.5
    # the radar reaches the fitted frame through radar -> LiDAR: at its true height (0.7 m) above the ground
    t_grid_radar = np.array(rep["extrinsic"]["T_grid_radar"])
    assert t_grid_radar[2, 3] == pytest.approx(0.7, abs=0.1)
    # data.base_to_lidar gives the frame by hand instead
    assert main(["labels", "--bag", str(bag), "--out", str(tmp_path / "hand"), "--no-progress",
                 "data.base_to_lidar=[0,0,2.0,0,0,0]"]) == 0
    (rep,) = json.loads((tmp_path / "hand" / "manifest.json").read_text())["bags"]
    assert rep["grid_frame"]["source"] == "config" and "ground_fit" not in rep


def test_ground_fit_by_hand_and_its_refusals():
    rng = np.random.default_rng(0)
    # a plane 1.5 m below a LiDAR rolled by 2 degrees (its z tips towards -y), plus a wall and noise
    roll = np.radians(2.0)
    up = np.array([0.0, np.sin(roll), np.cos(roll)])  # the true up in the LiDAR frame
    xy = rng.uniform(-20, 20, (3000, 2))
    e1, e2 = np.array([1.0, 0, 0]), np.cross(up, [1.0, 0, 0])
    ground = xy[:, :1] * e1 + xy[:, 1:] * e2 - 1.5 * up + rng.normal(0, 0.02, (3000, 1)) * up
    wall = np.column_stack([np.full(800, 8.0), rng.uniform(-5, 5, 800), rng.uniform(-1.4, 3, 800)])
    fit = fit_ground(np.concatenate([ground, wall]))
    assert fit.height == pytest.approx(1.5, abs=0.01)
    assert np.degrees(np.arccos(fit.normal @ up)) < 0.2
    t = fit.T_base_lidar
    np.testing.assert_allclose(t[:3, 3], [0, 0, fit.height], atol=1e-9)  # origin under the LiDAR
    assert abs((t[:3, :3] @ ground.T)[2].mean() + fit.height) < 0.01  # ground points at base z = 0
    assert abs((t[:3, :3] @ [1.0, 0, 0])[1]) < 1e-12  # base x: the LiDAR's x projected on the plane
    with pytest.raises(RollsError, match="only 0 LiDAR points below the sensor.*data.base_to_lidar"):
        fit_ground(wall[wall[:, 2] > 0])


def test_legacy_lidar_frame_grid_keeps_the_lidar_untouched(tmp_path):
    bag = sim_bag(tmp_path / "bag")
    cfg = from_dict(LabelsConfig, {"grid": LEGACY})
    rep = {}
    scans = list(iter_paired_scans(bag, cfg, rep))
    raw = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec: m for _, m in topic_messages(bag, "/lidar/points")}
    from msg_adapters import pointcloud2_to_features

    for s in scans:
        features = pointcloud2_to_features(raw[s.lidar_ns], {"power": ("intensity",), "doppler": ()}).features
        np.testing.assert_array_equal(s.lidar, features)
        np.testing.assert_array_equal(s.lidar_origin, np.zeros(3))
    assert rep["grid_frame"]["source"] == "lidar" and rep["grid_frame"]["T_grid_lidar"] == np.eye(4).tolist()
    # the simulator's ground truth (base frame) reaches the LiDAR-frame grid through /tf_static
    assert scans[0].gt is not None and rep["gt_frames"] == len(scans)


def test_height_map_measures_from_the_height_origin():
    base = GridSpec((0, 2), (0, 2), (-0.4, 2.0), 0.4)
    legacy = GridSpec((0, 2), (0, 2), (-2.0, 2.0), 0.4, "lidar", ground_aligned=False)
    pts = np.array([[0.5, 0.5, 1.3], [0.5, 0.5, 0.2], [1.5, 1.5, -0.3]])
    h, valid = height_map(pts, base)
    assert h[1, 1] == pytest.approx(1.3) and h[3, 3] == 0.0 and valid[3, 3]  # below the ground: clamped to 0
    h, _ = height_map(pts, legacy)
    assert h[1, 1] == pytest.approx(3.3) and h[3, 3] == pytest.approx(1.7)  # above the floor z = -2


def test_simulate_mount_heights_from_the_command_line(tmp_path, capsys):
    out = tmp_path / "bag"
    assert main(["simulate", "--frames", "1", "--out", str(out), "--quiet", "--radar-height", "0.5",
                 "--lidar-height", "1.2", "--set", "lidar.beams=16", "--set", "lidar.azimuth_steps=64"]) == 0
    ((_, tf),) = _tf_messages(out)
    z = {t.child_frame_id: t.transform.translation.z for t in tf.transforms}
    assert z == {"lidar": 1.2, "radar": 0.5, "base_link": 0.0}
    capsys.readouterr()
    assert main(["simulate", "--frames", "1", "--out", str(tmp_path / "x"), "--quiet", "--radar-height", "-0.1"]) == 1
    assert "radar_extrinsic.xyz: the mount height z must be > 0 m" in capsys.readouterr().err


def _tf_messages(bag):
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as r:
        conns = [c for c in r.connections if c.topic == "/tf_static"]
        return [(t, r.deserialize(raw, c.msgtype)) for c, t, raw in r.messages(conns)]
