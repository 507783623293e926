"""Simulated bags: DESIGN.md section 4 topics/types/frames/stamps, read back with rosbags and with
the independent ``mcap`` + ``mcap_ros2`` decoder; determinism; atomic output; the CLI."""
from __future__ import annotations

import numpy as np
import pytest

from msg_adapters import read_points
from rolls_core.cli import main as rolls_main
from rolls_core.sim import SimConfig, simulate_bag
from simdata import make_sim_bag, small_config

EXPECTED = {
    "/radar/points": ("sensor_msgs/msg/PointCloud2", "radar", [("x", 7), ("y", 7), ("z", 7), ("power", 7), ("doppler", 7)]),
    "/lidar/points": ("sensor_msgs/msg/PointCloud2", "lidar",
                      [("x", 7), ("y", 7), ("z", 7), ("intensity", 7), ("ring", 4), ("label", 2)]),
    "/lidar/points_clean": ("sensor_msgs/msg/PointCloud2", "lidar",
                            [("x", 7), ("y", 7), ("z", 7), ("intensity", 7), ("ring", 4), ("label", 2)]),
    "/eval/occupancy_gt": ("sensor_msgs/msg/PointCloud2", "base_footprint", [("x", 7), ("y", 7), ("z", 7), ("label", 2)]),
    "/eval/radar_motion": ("sensor_msgs/msg/PointCloud2", "radar", [("speed", 7)]),
    "/tf_static": ("tf2_msgs/msg/TFMessage", None, None),
    "/odom": ("nav_msgs/msg/Odometry", "odom", None),
}


def read_rosbags(path):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    out = {}
    with Reader(path) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, stamp, raw in reader.messages():
            out.setdefault(conn.topic, []).append((stamp, ts.deserialize_cdr(raw, conn.msgtype)))
    return types, out


def test_bag_topics_types_frames_stamps(tmp_path):
    bag = make_sim_bag(tmp_path, frames=4)
    types, msgs = read_rosbags(bag)
    assert types == {t: e[0] for t, e in EXPECTED.items()}
    for topic, (_, frame, fields) in EXPECTED.items():
        for stamp, msg in msgs[topic]:
            if frame is not None:
                assert msg.header.frame_id == frame
                assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == stamp  # header = bag time
            if fields is not None:
                assert [(f.name, f.datatype) for f in msg.fields] == fields and msg.height == 1
    lidar = np.array([s for s, _ in msgs["/lidar/points"]])
    radar = np.array([s for s, _ in msgs["/radar/points"]])
    assert len(lidar) == 4 and np.all(np.diff(lidar) == 100_000_000)  # 10 Hz
    assert np.allclose(np.diff(radar), 1e9 / 13, atol=1)  # 13 Hz
    assert len(radar) == 5 and not set(radar) & set(lidar)  # 0.4 s at 13 Hz, never simultaneous
    assert [s for s, _ in msgs["/lidar/points_clean"]] == list(lidar) == [s for s, _ in msgs["/eval/occupancy_gt"]]
    # the motion truth: one row per radar detection of the same stamp
    assert [(s, m.width) for s, m in msgs["/eval/radar_motion"]] == [(s, m.width) for s, m in msgs["/radar/points"]]
    # tf_static: base_link -> lidar / radar, offsets and small rotations, not identity; base_footprint ->
    # base_link the identity (the simulator's base_link lies on the ground)
    (_, tf), = msgs["/tf_static"]
    tfs = {t.child_frame_id: t for t in tf.transforms}
    assert set(tfs) == {"lidar", "radar", "base_link"}
    base = tfs["base_link"]
    assert base.header.frame_id == "base_footprint"
    tr, q = base.transform.translation, base.transform.rotation
    assert (tr.x, tr.y, tr.z, q.x, q.y, q.z, q.w) == (0, 0, 0, 0, 0, 0, 1)
    cfg = SimConfig()
    for child, ext in (("lidar", cfg.lidar_extrinsic), ("radar", cfg.radar_extrinsic)):
        t = tfs[child]
        assert t.header.frame_id == "base_link"
        tr = t.transform.translation
        np.testing.assert_allclose([tr.x, tr.y, tr.z], ext.xyz, atol=1e-12)
        q = t.transform.rotation
        assert 0.99 < q.w < 1.0 - 1e-6 and abs(q.x ** 2 + q.y ** 2 + q.z ** 2 + q.w ** 2 - 1) < 1e-9
    # odom: 50 Hz, base_link moving forward at 5-12 m/s
    odom = msgs["/odom"]
    assert len(odom) == 20 and all(m.child_frame_id == "base_link" for _, m in odom)
    speeds = np.array([m.twist.twist.linear.x for _, m in odom])
    assert np.all((speeds >= 5.0) & (speeds <= 12.0))
    pos = np.array([[m.pose.pose.position.x, m.pose.pose.position.y] for _, m in odom])
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    np.testing.assert_allclose(step, 0.5 * (speeds[1:] + speeds[:-1]) * 0.02, rtol=0.02)
    # point content: labels within 0..6, ground truth on the grid's voxel centres
    for _, m in msgs["/lidar/points_clean"]:
        p = read_points(m)
        assert p["label"].max() <= 6 and np.all(np.linalg.norm(np.column_stack([p["x"], p["y"], p["z"]]), axis=1) <= 120)
    gt = read_points(msgs["/eval/occupancy_gt"][0][1])
    assert len(gt) > 1000
    np.testing.assert_allclose((gt["x"] / 0.4) % 1.0, 0.5, atol=1e-3)
    assert set(np.unique(gt["label"])) <= set(range(1, 7))


def test_bag_reads_with_independent_mcap_decoder(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    bag = make_sim_bag(tmp_path, frames=4)
    _, msgs = read_rosbags(bag)
    (mcap_file,) = bag.glob("*.mcap")
    seen = {}
    with open(mcap_file, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            seen.setdefault(channel.topic, []).append((message.log_time, schema.name, decoded))
    assert {t: len(v) for t, v in seen.items()} == {t: len(v) for t, v in msgs.items()}
    for topic, items in seen.items():
        assert items[0][1] == EXPECTED[topic][0].replace("/msg/", "/msg/")
        for (stamp, _, dec), (stamp_r, ref) in zip(items, msgs[topic]):
            assert stamp == stamp_r
            if EXPECTED[topic][0].endswith("PointCloud2"):
                assert dec.header.frame_id == ref.header.frame_id and dec.width == ref.width
                assert bytes(dec.data) == ref.data.tobytes()
    (_, _, tf), = seen["/tf_static"]
    assert {t.child_frame_id for t in tf.transforms} == {"lidar", "radar", "base_link"}


def test_sqlite3_storage_reads_back(tmp_path):
    bag = make_sim_bag(tmp_path, frames=2, storage="sqlite3")
    assert list(bag.glob("*.db3"))
    types, msgs = read_rosbags(bag)
    assert len(msgs["/lidar/points"]) == 2 and types["/radar/points"] == "sensor_msgs/msg/PointCloud2"


def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    cfg = small_config(frames=3, seed=11)
    a = simulate_bag(cfg, tmp_path / "a", progress=False)
    b = simulate_bag(cfg, tmp_path / "b", progress=False)
    c = simulate_bag(small_config(frames=3, seed=12), tmp_path / "c", progress=False)
    _, ma = read_rosbags(a["bag"])
    _, mb = read_rosbags(b["bag"])
    _, mc = read_rosbags(c["bag"])
    for topic in ("/radar/points", "/lidar/points", "/lidar/points_clean", "/eval/occupancy_gt"):
        assert [m.data.tobytes() for _, m in ma[topic]] == [m.data.tobytes() for _, m in mb[topic]]
        assert [m.data.tobytes() for _, m in ma[topic]] != [m.data.tobytes() for _, m in mc[topic]]


def test_worker_processes_write_the_same_bytes(tmp_path):
    cfg = small_config(frames=3, seed=11)
    a = simulate_bag(cfg, tmp_path / "one", progress=False)
    b = simulate_bag(cfg, tmp_path / "two", progress=False, workers=2)
    _, ma = read_rosbags(a["bag"])
    _, mb = read_rosbags(b["bag"])
    assert ma.keys() == mb.keys()
    for topic in ma:
        assert [s for s, _ in ma[topic]] == [s for s, _ in mb[topic]]
        if topic not in ("/odom", "/tf_static"):
            assert [m.data.tobytes() for _, m in ma[topic]] == [m.data.tobytes() for _, m in mb[topic]]


def test_failed_run_leaves_nothing_behind(tmp_path, monkeypatch):
    from rolls_core.sim import simulate as simmod

    def boom(self, m):
        raise RuntimeError("radar exploded")

    monkeypatch.setattr(simmod.Simulator, "radar_frame", boom)
    with pytest.raises(RuntimeError, match="exploded"):
        simulate_bag(small_config(frames=2), tmp_path / "bag", progress=False)
    assert list(tmp_path.iterdir()) == []


def test_cli_simulate_with_preview_and_bad_input(tmp_path, capsys):
    out, png = tmp_path / "bag", tmp_path / "bev.png"
    rc = rolls_main(["simulate", "--scenario", "rural", "--weather", "smoke", "--frames", "2", "--seed", "3",
                     "--out", str(out), "--preview", str(png), "--quiet",
                     "--set", "lidar.beams=32", "--set", "lidar.azimuth_steps=256"])
    assert rc == 0 and (out / "metadata.yaml").exists() and png.stat().st_size > 20_000
    assert '"scenario": "rural"' in capsys.readouterr().out
    # rerunning replaces the old bag; a non-bag path is refused
    assert rolls_main(["simulate", "--frames", "1", "--out", str(out), "--quiet",
                       "--set", "lidar.beams=16", "--set", "lidar.azimuth_steps=64"]) == 0
    rc = rolls_main(["simulate", "--frames", "1", "--out", str(png), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1 and "not a rosbag2 directory" in err and err.count("\n") == 1
    assert rolls_main(["simulate", "--frames", "0", "--out", str(tmp_path / "x"), "--quiet"]) == 1
    assert "frames must be a positive integer" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag", "bev.png"]
