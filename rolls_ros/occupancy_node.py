"""``ros2 run rolls_ros occupancy_node``: radar PointCloud2 in, occupancy out (DESIGN.md section 7).

    ros2 run rolls_ros occupancy_node --ros-args --params-file params/occupancy_node.yaml
    .venv/bin/occupancy_node --ros-args --params-file params/occupancy_node.yaml

Thin by design: parameters come from :mod:`rolls_ros.params`, all work from
:class:`rolls_ros.pipeline.OccupancyPipeline` (the same object ``rolls replay`` uses). The
subscription callback only parks the newest cloud; one worker thread runs the pipeline and
publishes, so inference never blocks the executor, and a cloud that arrives while another is
pending replaces it (counted as dropped).
"""
from __future__ import annotations

import sys
import threading
import time
from typing import Any

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from rolls_core.errors import RollsError

from .params import NODE_NAME, PARAMS, SPECS, NodeConfig, ParamSpec

# DESIGN.md section 7: a late-joining navigation stack gets the last grid at once.
GRID_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)
OUTPUT_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)


def _descriptor(spec: ParamSpec) -> ParameterDescriptor:
    d = ParameterDescriptor(name=spec.name, description=spec.description, read_only=not spec.runtime,
                            additional_constraints=spec.constraint_text(),
                            # [] (not set) declares as a byte array: let a file's 3 doubles replace it
                            dynamic_typing=spec.kind == "float3_or_empty")
    if spec.kind == "int":
        d.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=1)]
    elif spec.kind == "float":
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.low), to_value=float(spec.high),
                                                     step=0.0)]
    return d


class OccupancyNode(Node):
    """The occupancy node. ``predictor`` (tests, benchmarks) skips loading the checkpoint
    parameter; otherwise a missing/foreign checkpoint raises :class:`RollsError` here."""

    def __init__(self, predictor: Any = None, **node_kwargs):
        super().__init__(NODE_NAME, **node_kwargs)
        from msg_adapters import rclpy_classes, rclpy_diagnostic_classes

        from .pipeline import OccupancyPipeline
        from .predictor import load_predictor

        try:
            for spec in PARAMS:
                try:
                    self.declare_parameter(spec.name, spec.default, _descriptor(spec))
                except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
                    # e.g. `-p threads:=0` or `-p threads:=two`: rclpy's own range / type check
                    raise RollsError(f"parameter {spec.name!r}: {exc}") from None
            config = NodeConfig.from_values({s.name: self._param_value(s.name) for s in PARAMS})
            if predictor is None:
                predictor = load_predictor(config)
            self.pipeline = OccupancyPipeline(predictor, config, rclpy_classes(), rclpy_diagnostic_classes(),
                                              log=self._log_input_notice)
        except RollsError:
            self.destroy_node()
            raise
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import OccupancyGrid
        from sensor_msgs.msg import Image, PointCloud2

        from .topics import (BEV_SEG_COLOR_TOPIC, BEV_SEG_TOPIC, DIAGNOSTICS_TOPIC, HEIGHT_TOPIC,
                             OCCUPANCY_3D_TOPIC, OCCUPANCY_TOPIC)

        self._occupancy_topic = OCCUPANCY_TOPIC
        self._outputs = {
            OCCUPANCY_TOPIC: self.create_publisher(OccupancyGrid, OCCUPANCY_TOPIC, GRID_QOS),
            HEIGHT_TOPIC: self.create_publisher(Image, HEIGHT_TOPIC, OUTPUT_QOS),
            OCCUPANCY_3D_TOPIC: self.create_publisher(PointCloud2, OCCUPANCY_3D_TOPIC, OUTPUT_QOS),
        }
        if predictor.has_bev_seg:
            self._outputs[BEV_SEG_TOPIC] = self.create_publisher(Image, BEV_SEG_TOPIC, OUTPUT_QOS)
            self._outputs[BEV_SEG_COLOR_TOPIC] = self.create_publisher(Image, BEV_SEG_COLOR_TOPIC, OUTPUT_QOS)
        else:
            self.get_logger().info(f"model {predictor.model_id} has no BEV segmentation head: "
                                   f"{BEV_SEG_TOPIC} is not published")
        self._diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)

        # Newest cloud wins: one slot, guarded by a condition the worker waits on.
        self._cv = threading.Condition()
        self._pending: tuple[Any, float] | None = None
        self._stop = False
        self._worker = threading.Thread(target=self._work, name="rolls-inference", daemon=True)
        self._worker.start()
        self.create_subscription(PointCloud2, config["input_topic"], self._on_cloud, qos_profile_sensor_data)
        self.create_timer(config["diagnostics_period"], self._publish_diagnostics)
        self.get_logger().info(
            f"model {predictor.model_id}: {config['input_topic']} ({config['radar_frame'] or 'any frame'}, sensor "
            f"{config['sensor']}) -> "
            f"{OCCUPANCY_TOPIC} in frame {predictor.grid.frame_id!r}, grid {predictor.grid.bev_shape} cells of "
            f"{predictor.grid.voxel_size[0]:g} m")

    def _log_input_notice(self, level: str, message: str) -> None:
        """The pipeline's once-only notices about the input (frame, zero stamp, range)."""
        if level == "warn":  # one call site per severity: rclpy refuses a severity change at one site
            self.get_logger().warning(message)
        else:
            self.get_logger().info(message)

    # ---- parameters -------------------------------------------------------------------------
    def _param_value(self, name: str) -> Any:
        value = self.get_parameter(name).value
        return list(value) if SPECS[name].kind.startswith("float3") else value

    def _changes(self, parameters) -> dict:
        return {p.name: (list(p.value) if p.name in SPECS and SPECS[p.name].kind.startswith("float3") else p.value)
                for p in parameters}

    def _validate_parameters(self, parameters) -> SetParametersResult:
        try:
            self.pipeline.check_pose(self.pipeline.config.replace(self._changes(parameters), running=True))
        except RollsError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters) -> None:
        config = self.pipeline.config.replace(self._changes(parameters))
        self.pipeline.apply_config(config)
        self.get_logger().info("parameters changed: " + ", ".join(f"{p.name}={p.value!r}" for p in parameters))

    # ---- data path --------------------------------------------------------------------------
    def _on_cloud(self, msg) -> None:
        arrived = time.perf_counter()
        self.pipeline.stats.arrival(time.monotonic())
        with self._cv:
            if self._pending is not None:
                self.pipeline.stats.count("clouds_dropped")
            self._pending = (msg, arrived)
            self._cv.notify()

    def _work(self) -> None:
        from .pipeline import InputRejected

        log = self.get_logger()
        while True:
            with self._cv:
                while self._pending is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                msg, arrived = self._pending
                self._pending = None
            taken = time.perf_counter()
            published: dict[str, float] = {}

            def emit(topic: str, message: Any) -> None:
                if not self._stop:
                    self._outputs[topic].publish(message)
                    published[topic] = time.perf_counter()

            try:
                out = self.pipeline.process(msg, emit)
            except InputRejected as exc:
                log.warning(f"skipped a radar cloud ({exc.kind}): {exc}", throttle_duration_sec=2.0)
                continue
            except RollsError as exc:
                log.error(f"inference failed: {exc}", throttle_duration_sec=2.0)
                continue
            except Exception as exc:  # noqa: BLE001 - a bug must not kill the node; counted and visible
                self.pipeline.stats.error("internal", f"{type(exc).__name__}: {exc}")
                log.error(f"internal error on a radar cloud: {type(exc).__name__}: {exc}",
                          throttle_duration_sec=2.0)
                continue
            if self._occupancy_topic in published:
                self.pipeline.stats.latency((published[self._occupancy_topic] - arrived) * 1e3,
                                            out.timings["predict"], (taken - arrived) * 1e3)

    def _publish_diagnostics(self) -> None:
        self._diag_pub.publish(self.pipeline.diagnostics(self.get_clock().now().nanoseconds))

    def destroy_node(self) -> None:
        worker = getattr(self, "_worker", None)
        if worker is not None:
            with self._cv:
                self._stop = True
                self._cv.notify()
            worker.join(timeout=10.0)
        super().destroy_node()


def _usage() -> str:
    lines = ["usage: occupancy_node [--ros-args --params-file params/occupancy_node.yaml [-p NAME:=VALUE ...]]",
             "", "Radar PointCloud2 -> /rolls/occupancy (OccupancyGrid), /rolls/height, /rolls/occupancy_3d,",
             "/diagnostics. Parameters (* = fixed once running):"]
    for s in PARAMS:
        extra = f" [{s.constraint_text()}]" if s.constraint_text() else ""
        lines.append(f"  {s.name}{'' if s.runtime else '*'} = {s.default!r}: {s.description}{extra}")
    return "\n".join(lines)


def main(args: list[str] | None = None) -> int:
    argv = list(sys.argv if args is None else args)
    own = argv[1:argv.index("--ros-args")] if "--ros-args" in argv else argv[1:]
    if "-h" in own or "--help" in own:
        print(_usage())
        return 0
    rclpy.init(args=argv)
    node = None
    status = 0
    try:
        node = OccupancyNode()
        rclpy.spin(node)
    except RollsError as exc:
        rclpy.logging.get_logger(NODE_NAME).fatal(f"cannot start: {exc}")
        status = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status


if __name__ == "__main__":
    sys.exit(main())
