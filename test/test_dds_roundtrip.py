"""Over real DDS, in one process: an rclpy publisher sends a PointCloud2 and an OccupancyGrid built
by msg_adapters, a subscriber receives them, and the adapters decode exactly what was sent."""
import os
import random
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

import msg_adapters as ma  # noqa: E402
from rolls_core.grid import GridSpec  # noqa: E402

# A domain of our own so that helpers running DDS tests beside us never cross-talk.
DOMAIN_ID = random.Random(os.getpid() ^ time.time_ns()).randint(100, 200)

TI_DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "velocity"], "formats": ["<f4"] * 5,
                     "offsets": [0, 4, 8, 16, 20], "itemsize": 32})


@pytest.fixture
def context():
    ctx = rclpy.Context()
    assert rclpy.init(context=ctx, domain_id=DOMAIN_ID) is None  # Jazzy: no context manager
    yield ctx
    rclpy.try_shutdown(context=ctx)


def test_pointcloud2_and_occupancy_grid_over_dds(context):
    live = ma.rclpy_classes()
    from nav_msgs.msg import OccupancyGrid
    from sensor_msgs.msg import PointCloud2

    rng = np.random.default_rng(7)
    points = np.zeros(5000, TI_DTYPE)
    for name in TI_DTYPE.names:
        points[name] = rng.uniform(-50, 50, points.size)
    points["x"][3] = np.nan  # travels as is, dropped and counted by the decoder
    cloud = ma.numpy_to_pointcloud2(points, live.header("radar", (1765, 250)), classes=live)
    spec = GridSpec()
    grid = rng.integers(-1, 101, spec.bev_shape).astype(np.int8)
    grid_msg = ma.numpy_to_occupancy_grid(grid, spec, live.header("lidar", (1765, 250)), live)

    pub_node = rclpy.create_node("adapters_pub", context=context)
    sub_node = rclpy.create_node("adapters_sub", context=context)
    executor = SingleThreadedExecutor(context=context)
    try:
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        reliable = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
        received = {}
        sub_node.create_subscription(PointCloud2, "/radar/points", lambda m: received.setdefault("cloud", m),
                                     reliable)
        sub_node.create_subscription(OccupancyGrid, "/rolls/occupancy", lambda m: received.setdefault("grid", m),
                                     latched)
        cloud_pub = pub_node.create_publisher(PointCloud2, "/radar/points", reliable)
        grid_pub = pub_node.create_publisher(OccupancyGrid, "/rolls/occupancy", latched)
        executor.add_node(pub_node)
        executor.add_node(sub_node)
        deadline = time.monotonic() + 30.0
        while len(received) < 2 and time.monotonic() < deadline:
            cloud_pub.publish(cloud)  # re-sent until discovery has matched the subscriber
            grid_pub.publish(grid_msg)
            executor.spin_once(timeout_sec=0.2)
        assert set(received) == {"cloud", "grid"}, f"received only {sorted(received)} within 30 s"
    finally:
        executor.shutdown()
        pub_node.destroy_node()
        sub_node.destroy_node()

    got = received["cloud"]
    assert got.header.frame_id == "radar" and (got.header.stamp.sec, got.header.stamp.nanosec) == (1765, 250)
    assert ma.read_points(got).tobytes() == points.tobytes()
    res = ma.pointcloud2_to_features(got)
    assert res.dropped_nonfinite == 1 and res.features.shape == (4999, 5)
    keep = np.arange(points.size) != 3
    want = np.stack([points[n][keep] for n in TI_DTYPE.names], axis=1)
    np.testing.assert_array_equal(res.features, want)

    back = ma.occupancy_grid_to_numpy(received["grid"])
    np.testing.assert_array_equal(back.grid, grid)
    assert back.frame_id == "lidar" and back.stamp == (1765, 250)
    assert back.origin == (0.0, pytest.approx(-25.6), 0.0) and back.resolution == pytest.approx(0.4)
