"""The occupancy node's lifecycle, driven by a real rclpy client through the lifecycle_msgs
services (``/occupancy_node/get_state``, ``/occupancy_node/change_state``) over DDS in a private
domain: which transitions publish grids, what a bad checkpoint does, and the executable with
``autostart:=false``."""
from __future__ import annotations

import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from test_node_support import NodeHarness, radar_points, random_checkpoint, real_predictor

pytest.importorskip("rclpy")
from lifecycle_msgs.msg import Transition  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


class LifecycleClient:
    """An OccupancyNode (``autostart`` false unless given) and a client node in one process:
    the client calls the node's lifecycle services, publishes radar clouds and keeps the grids
    and /diagnostics it receives."""

    def __init__(self, parameters: dict, predictor=None, context=None, start_node: bool = True):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from lifecycle_msgs.srv import ChangeState, GetState
        from msg_adapters import rclpy_classes
        from nav_msgs.msg import OccupancyGrid
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.parameter import Parameter
        from sensor_msgs.msg import PointCloud2

        from rolls_ros.occupancy_node import GRID_QOS, INPUT_QOS, OccupancyNode

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=random.randint(100, 200))
        self.node = None
        if start_node:
            overrides = [Parameter(k, value=v) for k, v in {"autostart": False, "radar_frame": "radar",
                                                            **parameters}.items()]
            self.node = OccupancyNode(predictor=predictor, context=self.context, parameter_overrides=overrides)
        self.client = rclpy.create_node("lifecycle_test_client", context=self.context)
        self.classes = rclpy_classes()
        self.grids: list = []
        self.diagnostics: list = []
        self.client.create_subscription(OccupancyGrid, "/rolls/occupancy", self.grids.append, GRID_QOS)
        self.client.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 10)
        self.pub = self.client.create_publisher(PointCloud2, "/radar/points", INPUT_QOS)
        self.get_state_srv = self.client.create_client(GetState, "/occupancy_node/get_state")
        self.change_state_srv = self.client.create_client(ChangeState, "/occupancy_node/change_state")
        self._types = (GetState, ChangeState)
        self.executor = SingleThreadedExecutor(context=self.context)
        for n in (self.node, self.client):
            if n is not None:
                self.executor.add_node(n)
        self._spin = threading.Thread(target=self.executor.spin, daemon=True)
        self._spin.start()

    def _call(self, srv, request, timeout: float = 60.0):
        assert srv.wait_for_service(timeout_sec=timeout), f"no service {srv.srv_name}"
        future = srv.call_async(request)
        deadline = time.monotonic() + timeout
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert future.done(), f"{srv.srv_name} did not answer"
        return future.result()

    def state(self) -> str:
        return self._call(self.get_state_srv, self._types[0].Request()).current_state.label

    def change(self, transition: int) -> bool:
        request = self._types[1].Request()
        request.transition.id = transition
        return self._call(self.change_state_srv, request).success

    def publishers(self) -> int:
        return self.client.count_publishers("/rolls/occupancy")

    def grid_for(self, sec: int, seconds: float = 10.0) -> bool:
        """Publish a cloud stamped ``sec`` every 0.2 s (sensor QoS is best effort) until its grid arrives."""
        from msg_adapters import numpy_to_pointcloud2

        msg = numpy_to_pointcloud2(radar_points(300, seed=sec), self.classes.header("radar", (sec, 0)),
                                   classes=self.classes)
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.pub.publish(msg)
            time.sleep(0.2)
            if any(g.header.stamp.sec == sec for g in self.grids):
                return True
        return False

    def wait_until(self, predicate, seconds: float = 10.0) -> bool:
        deadline = time.monotonic() + seconds
        while not predicate() and time.monotonic() < deadline:
            time.sleep(0.02)
        return predicate()

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        if self.node is not None:
            self.node.destroy_node()
        self.client.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture(scope="module")
def predictor(tmp_path_factory):
    return real_predictor(random_checkpoint(tmp_path_factory.mktemp("ckpt") / "random.pt"))


def test_a_client_drives_the_lifecycle_and_only_the_active_node_publishes(predictor):
    lc = LifecycleClient({}, predictor=predictor)
    try:
        assert lc.state() == "unconfigured"
        assert lc.node.pipeline is None and lc.publishers() == 0
        assert lc.change(Transition.TRANSITION_CONFIGURE) and lc.state() == "inactive"
        assert lc.node.pipeline.predictor is predictor and lc.publishers() == 0

        assert lc.change(Transition.TRANSITION_ACTIVATE) and lc.state() == "active"
        assert lc.wait_until(lambda: lc.pub.get_subscription_count() == 1 and lc.publishers() == 1)
        assert lc.grid_for(11)

        assert lc.change(Transition.TRANSITION_DEACTIVATE) and lc.state() == "inactive"
        assert lc.wait_until(lambda: lc.pub.get_subscription_count() == 0 and lc.publishers() == 0)
        assert not lc.grid_for(12, seconds=1.5)  # 7 clouds sent, none served
        assert lc.node.pipeline.predictor is predictor  # the model stays loaded
        lc.node._publish_diagnostics()
        assert lc.wait_until(lambda: lc.diagnostics and "inactive" in lc.diagnostics[-1].status[0].message)
        assert lc.diagnostics[-1].status[0].level == b"\x01"

        assert lc.change(Transition.TRANSITION_ACTIVATE) and lc.state() == "active"
        assert lc.grid_for(13)
        served = lc.node.pipeline.stats.snapshot()["clouds_received"]

        assert lc.change(Transition.TRANSITION_DEACTIVATE)
        assert lc.change(Transition.TRANSITION_CLEANUP) and lc.state() == "unconfigured"
        assert lc.node.pipeline is None  # the model is released
        assert lc.change(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN) and lc.state() == "finalized"
        assert lc.node.finalized.done()
        assert served >= 2 and all(g.header.stamp.sec != 12 for g in lc.grids)
    finally:
        lc.close()


@pytest.mark.parametrize("shutdown_from", ["inactive", "active"])
def test_shutdown_is_clean_from_a_configured_state(predictor, shutdown_from):
    lc = LifecycleClient({}, predictor=predictor)
    try:
        assert lc.change(Transition.TRANSITION_CONFIGURE)
        transition = Transition.TRANSITION_INACTIVE_SHUTDOWN
        if shutdown_from == "active":
            assert lc.change(Transition.TRANSITION_ACTIVATE) and lc.grid_for(21)
            transition = Transition.TRANSITION_ACTIVE_SHUTDOWN
        assert lc.change(transition) and lc.state() == "finalized"
        assert lc.node.pipeline is None and lc.node.finalized.result() == shutdown_from
        assert lc.wait_until(lambda: lc.pub.get_subscription_count() == 0 and lc.publishers() == 0)
    finally:
        lc.close()


def test_a_bad_checkpoint_fails_configure_with_the_reason_and_the_node_stays_unconfigured(tmp_path, capfd):
    bad = tmp_path / "not_a_checkpoint.pt"
    bad.write_text("not a checkpoint\n")
    lc = LifecycleClient({"checkpoint": str(bad)})
    try:
        assert lc.state() == "unconfigured"
        assert not lc.change(Transition.TRANSITION_CONFIGURE)
        assert lc.state() == "unconfigured" and lc.node.pipeline is None
        assert str(bad) in lc.node.configure_error
        # the node is alive: it answers, and a second try fails the same way
        assert not lc.change(Transition.TRANSITION_CONFIGURE) and lc.state() == "unconfigured"
        lc.node._publish_diagnostics()
        assert lc.wait_until(lambda: lc.diagnostics and "configure failed" in lc.diagnostics[-1].status[0].message)
        status = lc.diagnostics[-1].status[0]
        assert status.level == b"\x02" and str(bad) in status.message
        assert {kv.key: kv.value for kv in status.values}["lifecycle_state"] == "unconfigured"
    finally:
        lc.close()
    log = capfd.readouterr().err
    assert "configure failed, staying unconfigured" in log and str(bad) in log


def test_autostart_default_activates_at_construction(predictor):
    h = NodeHarness(predictor)  # the harness every node test uses: no autostart parameter given
    try:
        assert h.node.lifecycle_state == "active" and h.node.get_parameter("autostart").value is True
        assert h.pub.get_subscription_count() == 1
    finally:
        h.close()


def test_the_executable_with_autostart_false_waits_for_a_manager_and_exits_on_shutdown(tmp_path):
    ckpt = random_checkpoint(tmp_path / "random.pt")
    lc = LifecycleClient({}, start_node=False)
    env = {**os.environ, "ROS_DOMAIN_ID": str(lc.context.get_domain_id()), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([str(Path(sys.executable).with_name("occupancy_node")), "--ros-args", "-p",
                             "autostart:=false", "-p", f"checkpoint:={ckpt}", "-p", "radar_frame:=radar"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT)
    try:
        assert lc.state() == "unconfigured"
        assert lc.change(Transition.TRANSITION_CONFIGURE) and lc.change(Transition.TRANSITION_ACTIVATE)
        assert lc.grid_for(31, seconds=30)
        assert lc.change(Transition.TRANSITION_ACTIVE_SHUTDOWN)
        assert proc.wait(30) == 0  # the lifecycle's shutdown ends the process
    finally:
        if proc.poll() is None:
            proc.kill()
        lc.close()
    out = proc.stdout.read()
    assert "Traceback" not in out and "model random-test:" in out and "finalized" in out, out
