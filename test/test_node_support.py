"""Helpers (no tests) for the node and replay tests: a predictor from a real checkpoint, a
stand-in with the Predictor's whole interface and fixed outputs, and an in-process harness:
client publisher -> OccupancyNode -> client subscribers, over real DDS in a private ROS domain."""
from __future__ import annotations

import math
import random
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rolls_core.inference import DEFAULT_RADAR_MOUNT, RadarPose, mounting_ground, radar_mount

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MODEL = ROOT / "rolls_core" / "weights" / "default.pt"
RADAR_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("power", "<f4"), ("doppler", "<f4")])


def random_checkpoint(path: Path) -> Path:
    """A checkpoint of a randomly initialised RollsNet (default sizes, default grid) at ``path``."""
    import torch

    from rolls_core import checkpoint
    from rolls_core.grid import GridSpec
    from rolls_core.model import ModelConfig, RollsNet

    torch.manual_seed(0)
    return checkpoint.save(path, RollsNet(ModelConfig(), GridSpec()), stage="stage1", model_id="random-test")


def random_bev_seg_checkpoint(path: Path) -> Path:
    """A checkpoint of a randomly initialised network with a BEV segmentation head."""
    import torch

    from rolls_core import checkpoint
    from rolls_core.grid import GridSpec
    from rolls_core.model import ModelConfig
    from rolls_core.model.downstream import build_net

    torch.manual_seed(0)
    return checkpoint.save(path, build_net(ModelConfig(), GridSpec(), {"bev_seg": {}}), stage="bev_seg",
                           model_id="random-bev-seg")


# The simulator's LiDAR mount in its base frame (xyz m; roll pitch yaw 0.4 1.2 -0.6 deg in rad): the grid
# frame of the bundled legacy model, for a checkpoint that does not record it
SIM_LIDAR_IN_BASE = {"xyz": [1.1, 0.0, 1.85], "rpy": [math.radians(a) for a in (0.4, 1.2, -0.6)]}
# the same as node parameters
SIM_LIDAR_PARAMS = {"legacy.grid_in_base.xyz": SIM_LIDAR_IN_BASE["xyz"],
                    "legacy.grid_in_base.rpy": SIM_LIDAR_IN_BASE["rpy"]}


def real_predictor(path: Path | None, threads: int = 1):
    """The Predictor of checkpoint ``path`` (None: the bundled model, its legacy grid placed at the
    simulator's LiDAR mount when the checkpoint does not say)."""
    from rolls_core.inference import Predictor

    return Predictor.from_checkpoint(path, device="cpu", threads=threads,
                                     grid_in_base=SIM_LIDAR_IN_BASE if path is None else None)


class FakePredictor:
    """The Predictor's interface without a model, for tests of the pipeline's decode, frames and
    message layout. Grid: x 0..4, y -2..2, z 0..2 m in 1 m voxels, ground-aligned. The radar pose
    is the real :func:`rolls_core.inference.radar_mount` (``to_grid`` does the Predictor's
    arithmetic, the same checks) with a grid-referenced band; ``predict`` records the points in
    :attr:`seen` and returns ``occupancy [4, 4, 2]`` and ``obstacle_grid [4, 4]`` as given
    (default: all 0), visible where the obstacle grid is >= 0."""

    model_id, has_bev_seg = "fixed", False

    def __init__(self, occupancy: np.ndarray | None = None, obstacle_grid: np.ndarray | None = None,
                 input_range: dict | None = None):
        from types import SimpleNamespace

        from rolls_core.grid import GridSpec
        from rolls_core.inference import FovConfig, ObstacleConfig

        self.grid = GridSpec(x_range=(0, 4), y_range=(-2, 2), z_range=(0, 2), voxel_size=1.0)
        self.obstacle = ObstacleConfig(reference="grid")
        self.fov = self.model_fov = FovConfig()
        self.ckpt = SimpleNamespace(input_range=input_range)
        self.occupancy = np.zeros(self.grid.shape, np.float32) if occupancy is None else occupancy
        self.obstacle_grid = np.zeros(self.grid.bev_shape, np.int8) if obstacle_grid is None else obstacle_grid
        self.seen = None
        self.set_radar_pose(*DEFAULT_RADAR_MOUNT)

    def check_radar_pose(self, xyz, rpy) -> float:
        return radar_mount(self.grid, self.obstacle, np.eye(4), xyz, rpy)[1]

    def set_radar_pose(self, xyz, rpy) -> None:
        self.radar_pose, self.mount_ground_z = radar_mount(self.grid, self.obstacle, np.eye(4), xyz, rpy)

    def set_radar_pose_in_grid(self, xyz, rpy) -> None:
        self.radar_pose = RadarPose(xyz, rpy)
        self.mount_ground_z = mounting_ground(self.grid, self.obstacle, float(self.radar_pose.xyz[2]))

    def set_field_of_view(self, fov) -> None:
        self.fov = fov  # recorded only: the stand-in's visible cells are those of its obstacle grid

    def to_grid(self, points: np.ndarray) -> np.ndarray:
        return self.radar_pose.to_grid(points)

    def cell_range(self) -> np.ndarray:
        c = self.grid.voxel_centers()[:, :, 0, :2]
        return np.hypot(c[..., 0] - self.radar_pose.xyz[0], c[..., 1] - self.radar_pose.xyz[1])

    def predict(self, points: np.ndarray, bev_seg: bool = True, reach_m: float | None = None):
        from rolls_core.inference import OccupancyResult

        self.seen, self.reach_m = points, reach_m
        return OccupancyResult(occupancy=self.occupancy.copy(), obstacle_grid=self.obstacle_grid.copy(),
                               height_map=np.zeros(self.grid.bev_shape, np.float32),
                               visible=self.obstacle_grid >= 0, reach_m=reach_m)

    def logits(self, points: np.ndarray) -> np.ndarray:
        p = np.clip(self.occupancy, 1e-6, 1 - 1e-6)
        return np.log(p / (1 - p)).astype(np.float32)

    def finish_bev_seg(self) -> None:
        return None  # no BEV head


def require_default_model() -> None:
    if not DEFAULT_MODEL.is_file():
        pytest.skip(f"needs the trained default model {DEFAULT_MODEL.relative_to(ROOT)}, which does not exist yet "
                    "(a random model cannot place occupancy on obstacles)")


def radar_points(n: int, seed: int = 0) -> np.ndarray:
    """``[n]`` RADAR_DTYPE points in front of the radar (x 2..40 m, |y| < 15 m, |z| < 1 m)."""
    rng = np.random.default_rng(seed)
    p = np.zeros(n, RADAR_DTYPE)
    p["x"], p["y"], p["z"] = rng.uniform(2, 40, n), rng.uniform(-15, 15, n), rng.uniform(-1, 1, n)
    p["power"], p["doppler"] = rng.uniform(10, 40, n), rng.normal(0, 1, n)
    return p


def rss_bytes() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS")


class NodeHarness:
    """OccupancyNode + a client node in one process, spun by one executor thread.

    ``grids``/``heights``/``clouds3d``/``diagnostics``: received messages (rclpy objects), in
    arrival order. ``domain`` is a private ROS_DOMAIN_ID so parallel test runs cannot cross-talk.
    """

    def __init__(self, predictor: Any, parameters: dict | None = None):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from msg_adapters import rclpy_classes
        from nav_msgs.msg import OccupancyGrid
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.parameter import Parameter
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import Image, PointCloud2

        from rolls_ros.occupancy_node import GRID_QOS, OUTPUT_QOS, OccupancyNode

        self.domain = random.randint(100, 200)
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=self.domain)
        # the harness's clouds carry frame "radar": pinned, so that a wrong frame is rejected
        overrides = [Parameter(k, value=v) for k, v in {"radar_frame": "radar", **(parameters or {})}.items()]
        self.node = OccupancyNode(predictor=predictor, context=self.context, parameter_overrides=overrides)
        self.client = rclpy.create_node("test_client", context=self.context)
        self.classes = rclpy_classes()
        # Bounded: a load test receives thousands of messages, and the harness must not be what grows.
        self.grids, self.heights, self.clouds3d, self.diagnostics = (deque(maxlen=100) for _ in range(4))
        self._new = threading.Condition()

        def keep(store):
            def cb(msg):
                with self._new:
                    store.append(msg)
                    self._new.notify_all()
            return cb

        self.client.create_subscription(OccupancyGrid, "/rolls/occupancy", keep(self.grids), GRID_QOS)
        self.client.create_subscription(Image, "/rolls/height", keep(self.heights), OUTPUT_QOS)
        self.client.create_subscription(PointCloud2, "/rolls/occupancy_3d", keep(self.clouds3d), OUTPUT_QOS)
        self.client.create_subscription(DiagnosticArray, "/diagnostics", keep(self.diagnostics), 10)
        self.pub = self.client.create_publisher(PointCloud2, "/radar/points", qos_profile_sensor_data)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.client)
        self._spin = threading.Thread(target=self.executor.spin, daemon=True)
        self._spin.start()
        deadline = time.monotonic() + 10
        while (self.pub.get_subscription_count() == 0 or self.client.count_publishers("/rolls/occupancy") == 0) \
                and time.monotonic() < deadline:
            time.sleep(0.02)

    def cloud(self, points: np.ndarray, stamp=(1, 0), frame: str = "radar"):
        from msg_adapters import numpy_to_pointcloud2

        return numpy_to_pointcloud2(points, self.classes.header(frame, stamp), classes=self.classes)

    def wait(self, predicate, timeout: float = 20.0) -> bool:
        deadline = time.monotonic() + timeout
        with self._new:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._new.wait(left)
        return True

    def send_and_wait(self, msg, timeout: float = 20.0, retries: int = 3):
        """Publish ``msg`` (resending: sensor QoS is best effort) until its grid arrives; the grid."""
        key = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        for _ in range(retries):
            self.pub.publish(msg)
            if self.wait(lambda: any(_stamp(g) == key for g in self.grids), timeout / retries):
                return next(g for g in self.grids if _stamp(g) == key)
        raise AssertionError(f"no OccupancyGrid for the cloud stamped {key}")

    def last_diagnostics(self, after: float | None = None) -> dict:
        """The KeyValues of the newest /diagnostics status (waiting for one published after ``after``)."""
        n = len(self.diagnostics)
        if after is not None:
            self.node._publish_diagnostics()  # the timer would do it within diagnostics_period
            assert self.wait(lambda: len(self.diagnostics) > n, 10)
        status = self.diagnostics[-1].status[0]
        return {"level": status.level, "message": status.message, **{kv.key: kv.value for kv in status.values}}

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        self.client.destroy_node()
        rclpy.try_shutdown(context=self.context)


def publish_paced(harness: "NodeHarness", msgs: list, hz: float, seconds: float, first_sec: int) -> int:
    """Publish ``msgs`` round-robin at ``hz`` for ``seconds`` (stamps ``first_sec``, +1 s each, so
    every cloud is fresh); returns how many were sent."""
    t0, i = time.monotonic(), 0
    while time.monotonic() - t0 < seconds:
        msg = msgs[i % len(msgs)]
        msg.header.stamp.sec = first_sec + i
        harness.pub.publish(msg)
        i += 1
        time.sleep(max(0.0, t0 + i / hz - time.monotonic()))
    return i


def _stamp(msg) -> tuple[int, int]:
    return msg.header.stamp.sec, msg.header.stamp.nanosec


def grid_array(msg) -> np.ndarray:
    from msg_adapters import occupancy_grid_to_numpy

    return np.array(occupancy_grid_to_numpy(msg).grid)


def sim_bag(tmp_path: Path, frames: int = 6, seed: int = 0, weather: str = "clear") -> Path:
    """A small simulated urban bag (the project's test fixture)."""
    from simdata import make_sim_bag

    return make_sim_bag(tmp_path, scenario="urban", weather=weather, frames=frames, seed=seed, small=True)


def bag_messages(bag: Path, topic: str) -> list[tuple[int, Any]]:
    """``(header stamp ns, rosbags message)`` of every message on ``topic``, in bag order."""
    from rolls_core.data.bags import topic_messages

    return topic_messages(bag, topic)


def bag_raw(bag: Path, topic: str) -> list[tuple[int, bytes]]:
    """``(bag timestamp ns, raw CDR)`` of ``topic``."""
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(bag)]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return [(t, bytes(raw)) for _, t, raw in reader.messages(connections=conns)]


def gt_obstacle_cells(gt_msg: Any, grid: Any) -> np.ndarray:
    """``[X, Y]`` bool: BEV cells holding a simulator ground-truth voxel of an object
    (/eval/occupancy_gt labels >= 2: building, vehicle, pedestrian, vegetation, pole; not ground)."""
    from msg_adapters import read_points

    gt = read_points(gt_msg)
    xyz = np.stack([gt["x"], gt["y"], gt["z"]], axis=1).astype(np.float64)
    keep = (gt["label"] >= 2) & grid.in_bounds(xyz)
    cells = grid.point_to_cell(xyz[keep])
    out = np.zeros(grid.bev_shape, bool)
    out[cells[:, 0], cells[:, 1]] = True
    return out


def lidar_ground_cells(lidar_msg: Any, grid: Any, t_grid_lidar: np.ndarray | None = None) -> np.ndarray:
    """``[X, Y]`` bool: BEV cells where the LiDAR scan has a ground return (label 1), i.e. where
    the LiDAR saw that nothing stands between it and the ground; ``t_grid_lidar`` (4x4) maps the
    scan into the grid frame (None: the grid frame is the LiDAR frame)."""
    from msg_adapters import read_points

    pts = read_points(lidar_msg)
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
    if t_grid_lidar is not None:
        xyz = xyz @ t_grid_lidar[:3, :3].T + t_grid_lidar[:3, 3]
    keep = (pts["label"] == 1) & grid.in_bounds(xyz)
    cells = grid.point_to_cell(xyz[keep])
    out = np.zeros(grid.bev_shape, bool)
    out[cells[:, 0], cells[:, 1]] = True
    return out
