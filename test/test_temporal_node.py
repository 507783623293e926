"""The temporal input in the node, the pipeline and ``rolls replay``: K scans into the model,
/odom as an optional subscription, /rolls/dynamic and /rolls/dynamic/grid, and the diagnostics
saying which ego motion was used."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from test_node_support import FakePredictor, NodeHarness, bag_messages, random_checkpoint, sim_bag

from rolls_core.cli import main as rolls
from rolls_core.grid import GridSpec


def _static_cloud(n: int = 40) -> np.ndarray:
    """``[n]`` x y z power doppler points of a still scene seen by a still radar (Doppler 0), all
    inside FakePredictor's 4 x 4 m grid once moved by the default mount (radar at x 3.6 m)."""
    from test_node_support import RADAR_DTYPE

    rng = np.random.default_rng(0)
    p = np.zeros(n, RADAR_DTYPE)
    p["x"], p["y"], p["z"] = rng.uniform(0.05, 0.35, n), rng.uniform(-1.5, 1.5, n), rng.uniform(-0.5, 1.0, n)
    p["power"] = 20.0
    return p


def _pipeline(params: dict):
    from msg_adapters import rosbags_classes, rosbags_diagnostic_classes

    from rolls_ros.params import NodeConfig
    from rolls_ros.pipeline import OccupancyPipeline

    c = rosbags_classes()
    return OccupancyPipeline(FakePredictor(), NodeConfig().replace(params), c, rosbags_diagnostic_classes(c.typestore)), c


def _cloud(c, pts, sec: int, nanosec: int = 0):
    from msg_adapters import numpy_to_pointcloud2

    return numpy_to_pointcloud2(pts, c.header("radar", (sec, nanosec)), classes=c)


def test_one_scan_gives_the_model_the_decoded_cloud_unchanged():
    pts = _static_cloud()
    seen = {}
    for dynamic in (False, True):
        p, c = _pipeline({"temporal.k": 1, "publish.dynamic": dynamic})
        out = p.process(_cloud(c, pts, 1))
        seen[dynamic] = (p.predictor.seen, bytes(out.messages["/rolls/occupancy"].data))
        assert ("/rolls/dynamic" in out.messages) is dynamic
    # what the model reads: the decoded points moved by the mount, as without a temporal input
    p, c = _pipeline({})
    decoded, _, _ = p.decode(_cloud(c, pts, 1))
    expected = p.predictor.to_grid(decoded)
    for points, grid in seen.values():
        np.testing.assert_array_equal(points, expected)  # bit for bit
        assert grid == seen[False][1]


def test_k_scans_give_the_model_the_older_scans_too():
    p, c = _pipeline({"temporal.k": 2})
    pts = _static_cloud()
    p.process(_cloud(c, pts, 1))
    assert len(p.predictor.seen) == len(pts) and p.temporal_status["mode"] == "single"
    p.process(_cloud(c, pts, 1, 100_000_000))  # 0.1 s later, the radar still (Doppler 0: ego velocity 0)
    one = p.predictor.to_grid(p.decode(_cloud(c, pts, 1))[0])
    assert p.temporal_status["mode"] == "doppler" and p.temporal_status["k"] == 2
    np.testing.assert_allclose(p.predictor.seen, np.concatenate([one, one]), atol=1e-5)  # the older scan first
    values = {kv.key: kv.value for kv in p.diagnostics(1).status[0].values}
    assert values["temporal.mode"] == "doppler" and values["temporal.k"] == "2" and values["temporal.k_max"] == "2"
    assert values["temporal.ego_source"] == "doppler" and values["temporal.fallback"] == "no_odom"
    assert values["temporal.ego_velocity"] == "0.000 0.000 0.000"


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return random_checkpoint(tmp_path_factory.mktemp("ckpt") / "random.pt")


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    return sim_bag(tmp_path_factory.mktemp("sim"), frames=6, seed=3)


@pytest.mark.parametrize("odom", [True, False])
def test_replay_with_three_scans_writes_the_dynamic_topics(ckpt, bag, tmp_path, capsys, odom):
    from msg_adapters import occupancy_grid_to_numpy, read_points

    out = tmp_path / "out"
    args = ["replay", "--bag", str(bag), "--out", str(out), "--checkpoint", str(ckpt), "--scans", "3"]
    assert rolls(args + ([] if odom else ["--no-odom"])) == 0
    printed = capsys.readouterr().out
    assert f"temporal: k 3, odometry {'/odom' if odom else 'none'}" in printed
    stamps = [s for s, _ in bag_messages(bag, "/radar/points")]
    clouds, grids = bag_messages(out, "/rolls/dynamic"), bag_messages(out, "/rolls/dynamic/grid")
    assert [s for s, _ in clouds] == stamps and [s for s, _ in grids] == stamps  # one each per radar cloud
    for (_, cloud), (_, grid) in zip(clouds, grids):
        assert cloud.header.frame_id == "base_footprint" and [f.name for f in cloud.fields] == [
            "x", "y", "z", "v_r_comp", "power"]
        g = occupancy_grid_to_numpy(grid)
        assert g.frame_id == "base_footprint" and g.grid.shape == (128, 128)
        assert g.resolution == pytest.approx(0.4) and g.origin[:2] == pytest.approx((0.0, -25.6))
        assert set(np.unique(g.grid)) <= {-1, 0, 100}
        pts = read_points(cloud)
        xyz = np.column_stack([pts["x"], pts["y"], pts["z"]])
        cells = GridSpec().point_to_cell(xyz[GridSpec().in_bounds(xyz)])
        assert (g.grid[cells[:, 0], cells[:, 1]] == 100).all()  # each moving point's cell is marked
    assert sum(len(read_points(m)) for _, m in clouds) > 0  # the urban scene's traffic is seen moving
    diag = {kv.key: kv.value for kv in bag_messages(out, "/diagnostics")[-1][1].status[0].values}
    assert diag["temporal.k"] == "3" and diag["temporal.mode"] == ("odom" if odom else "doppler")
    assert diag["temporal.ego_source"] == ("odom" if odom else "doppler")


def _odometry(sec: float, vx: float = 0.0):
    from nav_msgs.msg import Odometry

    msg = Odometry()
    msg.header.frame_id, msg.child_frame_id = "odom", "base_footprint"
    msg.header.stamp.sec, msg.header.stamp.nanosec = int(sec), int(round((sec % 1) * 1e9))
    msg.pose.pose.position.x = vx * sec
    msg.pose.pose.orientation.w = 1.0
    msg.twist.twist.linear.x = vx
    return msg


def _subscribers(h: NodeHarness, topic: str, n: int, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while h.client.count_subscribers(topic) != n and time.monotonic() < deadline:
        time.sleep(0.02)
    return h.client.count_subscribers(topic) == n


def test_node_subscribes_to_odometry_only_when_asked():
    h = NodeHarness(FakePredictor())
    try:
        assert _subscribers(h, "/radar/points", 1) and _subscribers(h, "/odom", 0, timeout=0.5)
    finally:
        h.close()


def test_node_uses_odometry_and_reports_the_fallback_when_it_stops():
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from nav_msgs.msg import Odometry

    h = NodeHarness(FakePredictor(), {"temporal.k": 3, "odom_topic": "/odom"})
    try:
        assert _subscribers(h, "/odom", 1)
        odom = h.client.create_publisher(Odometry, "/odom", QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
        for i in range(8):  # 10 Hz from 0.9 s to 1.6 s: covers the clouds at 1.0 .. 1.2 s
            odom.publish(_odometry(0.9 + 0.1 * i))
        deadline = time.monotonic() + 5.0
        while len(h.node.pipeline.temporal.odom) < 8 and time.monotonic() < deadline:
            time.sleep(0.02)
        pts = _static_cloud()
        for ns in (0, 100_000_000, 200_000_000):
            h.send_and_wait(h.cloud(pts, stamp=(1, ns)))
        d = h.last_diagnostics(after=0)
        assert d["temporal.mode"] == "odom" and d["temporal.k"] == "3" and d["temporal.ego_source"] == "odom"
        assert d["temporal.fallback"] == "" and d["temporal.odom_topic"] == "/odom"
        h.send_and_wait(h.cloud(pts, stamp=(1, 900_000_000)))  # odometry ended at 1.6 s
        d = h.last_diagnostics(after=0)
        assert "odom_stale" in d["temporal.fallback"] and d["temporal.ego_source"] != "odom"
        assert d["temporal.mode"] in ("doppler", "single")
        h.node.trigger_deactivate()
        assert _subscribers(h, "/odom", 0)  # deactivate removes the subscription with the others
    finally:
        h.close()
