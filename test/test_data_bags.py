"""Bags -> paired scans -> cache: pairing, /tf_static chains, config extrinsics, ROS 1 vs ROS 2,
truncated bags. The bags are written here with rosbags (small, hand-checkable scenes)."""
import json

import numpy as np
import pytest

from msg_adapters import numpy_to_pointcloud2
from rolls_core.config import from_dict
from rolls_core.data import LabelsConfig, RollsDataset, build_cache
from rolls_core.data.bags import iter_paired_scans
from rolls_core.geometry import StaticTransforms, from_xyz_rpy, quaternion_to_matrix, rpy_to_matrix
from rolls_core.data.pairing import pair_by_stamp
from rolls_core.errors import RollsError

RADAR_DT = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("power", "<f4"), ("doppler", "<f4")])
LIDAR_DT = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2")])
# base_link -> lidar: 1 m up; base_link -> radar: 2 m forward, 0.5 m up, yawed +90 degrees
TF_CHAIN = [("base_link", "lidar", (0.0, 0.0, 1.0), (0, 0, 0, 1)),
            ("base_link", "radar", (2.0, 0.0, 0.5), (0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)))]


def wall_scan(n=600, x=10.0, seed=0):
    """LiDAR returns from a wall 10 m ahead (LiDAR frame)."""
    rng = np.random.default_rng(seed)
    a = np.zeros(n, LIDAR_DT)
    a["x"], a["y"], a["z"] = x, rng.uniform(-5, 5, n), rng.uniform(-1, 1, n)
    a["intensity"], a["ring"] = rng.uniform(0, 50, n), np.arange(n) % 16
    return a


def radar_scan(points):
    a = np.zeros(len(points), RADAR_DT)
    for i, name in enumerate(RADAR_DT.names):
        a[name] = [p[i] for p in points]
    return a


def write_bag(path, radar_stamps, lidar_stamps, tf=TF_CHAIN, ros1=False, radar_pts=((0.0, -8.0, 0.5, 7.0, 1.5),),
              radar_frame="radar", lidar_frame="lidar", radar_topic="/radar/points", lidar_topic="/lidar/points",
              lidar_scan=None):
    """A bag with radar / LiDAR clouds at the given stamps (ns) and an optional /tf_static;
    ``lidar_scan(k)`` -> structured array of the k-th LiDAR scan (default :func:`wall_scan`)."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)
    if "tf2_msgs/msg/TFMessage" not in ts.types:  # the noetic store lacks tf2_msgs
        from rosbags.typesys import get_types_from_msg

        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    T = ts.types
    PC2, PF, Hdr, Time = (T["sensor_msgs/msg/PointCloud2"], T["sensor_msgs/msg/PointField"],
                          T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"])

    def header(frame, ns):
        stamp = Time(sec=int(ns // 10**9), nanosec=int(ns % 10**9))
        return Hdr(seq=0, stamp=stamp, frame_id=frame) if ros1 else Hdr(stamp=stamp, frame_id=frame)

    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    msgs = []  # (log time, topic, type, raw)
    for k, ns in enumerate(radar_stamps):
        m = numpy_to_pointcloud2(radar_scan(radar_pts), header(radar_frame, ns), PC2, PF, data_as="ndarray")
        msgs.append((ns, radar_topic, PC2.__msgtype__, ser(m, PC2.__msgtype__)))
    for k, ns in enumerate(lidar_stamps):
        scan = wall_scan(seed=k) if lidar_scan is None else lidar_scan(k)
        m = numpy_to_pointcloud2(scan, header(lidar_frame, ns), PC2, PF, data_as="ndarray")
        msgs.append((ns, lidar_topic, PC2.__msgtype__, ser(m, PC2.__msgtype__)))
    if tf:
        TS, TF, Tr, V, Q = (T["geometry_msgs/msg/TransformStamped"], T["tf2_msgs/msg/TFMessage"],
                            T["geometry_msgs/msg/Transform"], T["geometry_msgs/msg/Vector3"],
                            T["geometry_msgs/msg/Quaternion"])
        items = [TS(header=header(p, 0), child_frame_id=c, transform=Tr(translation=V(x=t[0], y=t[1], z=t[2]),
                    rotation=Q(x=q[0], y=q[1], z=q[2], w=q[3]))) for p, c, t, q in tf]
        msgs.append((0, "/tf_static", TF.__msgtype__, ser(TF(transforms=items), TF.__msgtype__)))
    msgs.sort(key=lambda m: m[0])
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    with writer:
        conns = {}
        for ns, topic, typ, raw in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, typ, typestore=ts)
            writer.write(conns[topic], max(int(ns), 1), raw)
    return path


# these hand-made scenes have no ground: they are labelled in the LiDAR frame (a legacy grid)
LIDAR_GRID = {"frame_id": "lidar", "ground_aligned": False, "z_range": [-3.0, 3.0]}


def small_cfg(**data):
    return from_dict(LabelsConfig, {"data": data, "grid": LIDAR_GRID, "queries": {"num_queries": 128}})


MS = 1_000_000


# ---- pairing ------------------------------------------------------------------------------
def test_pairing_with_jitter_and_beyond_tolerance():
    rng = np.random.default_rng(0)
    lidar = np.arange(20) * 100 * MS  # 10 Hz
    radar = lidar + rng.integers(-30, 31, 20) * MS  # +-30 ms jitter, within 50 ms
    radar_shuffled = radar[::-1]
    p = pair_by_stamp(radar_shuffled, lidar, 0.05)
    np.testing.assert_array_equal(p.lidar_index, np.arange(20)[::-1])
    np.testing.assert_array_equal(p.offset_ns, lidar[::-1] - radar_shuffled)
    assert p.unpaired == 0
    sparse = np.arange(10) * 200 * MS  # 5 Hz LiDAR; radar 51 ms before or after each scan
    radar = sparse + np.where(np.arange(10) % 2, 51, -51) * MS
    far = pair_by_stamp(radar, sparse, 0.05)
    assert far.unpaired == 10 and np.all(far.lidar_index == -1)
    assert pair_by_stamp(radar, sparse, 0.052).lidar_index.tolist() == list(range(10))
    edge = pair_by_stamp([50 * MS, 149 * MS], [0, 100 * MS, 200 * MS], 0.05)
    assert edge.lidar_index.tolist() == [0, 1]  # exactly 50 ms pairs (tie -> earlier); 149 ms -> 100 (49 ms)
    assert pair_by_stamp([1, 2], [], 0.05).unpaired == 2


# ---- extrinsics ---------------------------------------------------------------------------
def test_quaternion_and_rpy_agree():
    q = (0, 0, np.sin(0.3), np.cos(0.3))  # yaw 0.6 rad
    np.testing.assert_allclose(quaternion_to_matrix(q), rpy_to_matrix((0, 0, 0.6)), atol=1e-12)
    r = rpy_to_matrix((0.1, -0.2, 0.3))
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)


def test_tf_chain_composes_by_hand():
    tf = StaticTransforms()
    for p, c, t, q in TF_CHAIN:
        tf.add(p, c, from_xyz_rpy([*t, 0, 0, 0]) @ np.block([[quaternion_to_matrix(q), np.zeros((3, 1))], [0, 0, 0, 1]]))
    T = tf.lookup("lidar", "radar")
    # radar point (0, -8, 0.5): yaw +90 -> base (8, 0, 0.5) + (2, 0, 0.5) = (10, 0, 1.0); lidar is 1 m up -> (10, 0, 0)
    np.testing.assert_allclose(T @ [0, -8, 0.5, 1], [10, 0, 0, 1], atol=1e-9)
    assert tf.lookup("lidar", "camera") is None


def test_bag_with_tf_static_chain_puts_the_radar_point_on_the_wall(tmp_path):
    bag = write_bag(tmp_path / "tf", [100 * MS, 200 * MS], [110 * MS, 190 * MS])
    report = {}
    scans = list(iter_paired_scans(bag, small_cfg(), report))
    assert [s.index for s in scans] == [0, 1]
    np.testing.assert_allclose(scans[0].radar, [[10.0, 0.0, 0.0, 7.0, 1.5]], atol=1e-5)
    assert scans[0].lidar.shape == (600, 5) and np.all(scans[0].lidar[:, 0] == 10.0)
    assert np.all(scans[0].lidar[:, 4] == 0) and scans[0].lidar[:, 3].max() > 1  # intensity column
    assert report["extrinsic"]["source"] == "tf_static" and report["paired"] == 2
    assert (scans[0].radar_ns, scans[0].lidar_ns) == (100 * MS, 110 * MS)
    (bare,) = bag.glob("*.mcap")  # the storage file alone, without metadata.yaml, reads the same
    np.testing.assert_array_equal(next(iter_paired_scans(bare, small_cfg())).radar, scans[0].radar)


def test_bag_without_tf_uses_the_config_or_fails_naming_both_frames(tmp_path):
    bag = write_bag(tmp_path / "notf", [100 * MS], [100 * MS], tf=None)
    with pytest.raises(RollsError, match="radar frame 'radar' to LiDAR frame 'lidar'"):
        list(iter_paired_scans(bag, small_cfg()))
    # the same chain given in the config: radar at (2, 0, -0.5) in the LiDAR frame, yawed +90 degrees
    cfg = small_cfg(radar_to_lidar=[2.0, 0.0, -0.5, 0.0, 0.0, np.pi / 2])
    report = {}
    (scan,) = iter_paired_scans(bag, cfg, report)
    np.testing.assert_allclose(scan.radar[0, :3], [10.0, 0.0, 0.0], atol=1e-5)
    assert report["extrinsic"]["source"] == "config"


def test_unpaired_scans_are_counted(tmp_path):
    bag = write_bag(tmp_path / "gap", [0, 100 * MS, 200 * MS, 300 * MS], [5 * MS, 290 * MS])
    report = {}
    scans = list(iter_paired_scans(bag, small_cfg(), report))
    assert [s.index for s in scans] == [0, 3] and report["unpaired_radar"] == 2


def test_missing_topic_is_named(tmp_path):
    bag = write_bag(tmp_path / "t", [0], [0], radar_topic="/oculii_radar/point_cloud")
    with pytest.raises(RollsError, match="no radar topic '/radar/points'.*oculii"):
        list(iter_paired_scans(bag, small_cfg()))
    (scan,) = iter_paired_scans(bag, small_cfg(preset="msc_rad4r", lidar_topic="/lidar/points"))
    assert scan.radar.shape == (1, 5)
    with pytest.raises(RollsError, match="topic '/tf_static' has type tf2_msgs/msg/TFMessage, expected"):
        list(iter_paired_scans(bag, small_cfg(preset="msc_rad4r", lidar_topic="/tf_static")))


# ---- ROS 1 vs ROS 2, cache ------------------------------------------------------------------
def test_ros1_bag_reads_and_labels_like_its_ros2_twin(tmp_path):
    stamps_r, stamps_l = [100 * MS, 200 * MS, 300 * MS], [90 * MS, 210 * MS, 330 * MS]
    b2 = write_bag(tmp_path / "twin", stamps_r, stamps_l)
    b1 = write_bag(tmp_path / "twin.bag", stamps_r, stamps_l, ros1=True)
    cfg = small_cfg()
    m2 = build_cache([b2], tmp_path / "c2", cfg, progress=False, log=lambda m: None)
    m1 = build_cache([b1], tmp_path / "c1", cfg, progress=False, log=lambda m: None)
    assert m1["frames"] == m2["frames"] == 3
    d1, d2 = RollsDataset(tmp_path / "c1"), RollsDataset(tmp_path / "c2")
    for i in range(3):
        f1, f2 = d1.frame(i), d2.frame(i)
        assert f1["frame_id"] == f2["frame_id"] == f"twin:{i}"  # same stem -> same per-frame rng
        for key in ("radar", "lidar", "queries", "query_labels", "height_map", "height_valid", "radar_mask", "stamps"):
            np.testing.assert_array_equal(f1[key], f2[key], err_msg=key)
    np.testing.assert_allclose(d1.frame(0)["radar"][0, :3], [10, 0, 0], atol=1e-4)


def test_truncated_bag_is_named_and_the_good_ones_are_cached(tmp_path):
    good1 = write_bag(tmp_path / "good1", [100 * MS], [100 * MS])
    good2 = write_bag(tmp_path / "good2.bag", [100 * MS, 200 * MS], [100 * MS, 200 * MS], ros1=True)
    bad = write_bag(tmp_path / "bad", [100 * MS, 200 * MS], [100 * MS, 200 * MS])
    (mcap,) = bad.glob("*.mcap")  # a rosbag2 is a directory: metadata.yaml + the storage file
    mcap.write_bytes(mcap.read_bytes()[:64])  # cut before the first message: nothing to recover
    logs = []
    man = build_cache([good1, bad, good2], tmp_path / "cache", small_cfg(), progress=False, log=logs.append)
    assert man["frames"] == 3
    status = {b["stem"]: b["status"] for b in man["bags"]}
    assert status == {"good1": "ok", "bad": "failed", "good2": "ok"}
    assert any("bad" in line for line in logs)
    on_disk = json.loads((tmp_path / "cache" / "manifest.json").read_text())
    assert "bad" not in {s["bag"] for s in on_disk["shards"]}
    assert len(RollsDataset(tmp_path / "cache")) == 3


def test_all_bags_bad_is_an_error_and_leaves_nothing(tmp_path):
    bad = tmp_path / "bad.bag"
    bad.write_bytes(b"#ROSBAG V2.0\n garbage")
    with pytest.raises(RollsError, match="no frame could be labelled.*bad.bag"):
        build_cache([bad], tmp_path / "cache", small_cfg(), progress=False, log=lambda m: None)
    assert not (tmp_path / "cache").exists() and not list(tmp_path.glob(".cache*"))


def test_rolls_labels_command_builds_reuses_and_rebuilds(tmp_path, capsys):
    from rolls_core.cli import main

    bag = write_bag(tmp_path / "run", [100 * MS, 200 * MS], [100 * MS, 200 * MS])
    argv = ["labels", "--bag", str(bag), "--out", str(tmp_path / "cache"), "--no-progress", "grid.frame_id=lidar",
            "grid.ground_aligned=false", "grid.z_range=[-3,3]"]
    assert main(argv + ["queries.num_queries=64"]) == 0
    out = capsys.readouterr().out
    assert "wrote" in out and "2 frames from 1 bag(s)" in out and "radar->lidar from tf_static" in out
    assert main(argv + ["queries.num_queries=64"]) == 0
    assert "reused" in capsys.readouterr().out
    assert main(argv + ["queries.num_queries=32"]) == 0
    assert "wrote" in capsys.readouterr().out and RollsDataset(tmp_path / "cache").frame(0)["queries"].shape == (32, 3)
    assert main(argv + ["queries.num_querys=32"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown key(s) ['num_querys']" in err
