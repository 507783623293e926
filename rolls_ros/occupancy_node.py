"""``ros2 run rolls_ros occupancy_node``: radar PointCloud2 in, occupancy out (DESIGN.md section 7).

    ros2 run rolls_ros occupancy_node --ros-args --params-file params/occupancy_node.yaml
    .venv/bin/occupancy_node --ros-args --params-file params/occupancy_node.yaml
    .venv/bin/occupancy_node --ros-args -p autostart:=false     # a lifecycle manager drives it

Thin by design: parameters come from :mod:`rolls_ros.params`, all work from
:class:`rolls_ros.pipeline.OccupancyPipeline` (the same object ``rolls replay`` uses). A
managed (lifecycle) node: configure loads the model and checks every parameter, activate
creates the subscriptions (the radar; ``odom_topic`` when set) and the output publishers,
deactivate removes them (the model stays),
cleanup releases the model; ``autostart`` (default) runs configure + activate at start. The
subscription callback only parks the newest cloud; one worker thread runs the pipeline and
publishes, so inference never blocks the executor, and a cloud that arrives while another is
pending replaces it (counted as dropped).
"""
from __future__ import annotations

import importlib
import sys
import threading
import time
from typing import Any

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.task import Future

from rolls_core.errors import RollsError

from .health import ERROR, WARN
from .params import NODE_NAME, PARAMS, SPECS, NodeConfig, ParamSpec
from .topics import (BEV_SEG_COLOR_TOPIC, BEV_SEG_TOPIC, DIAGNOSTICS_TOPIC, DYNAMIC_GRID_TOPIC, DYNAMIC_TOPIC,
                     HEIGHT_TOPIC, OCCUPANCY_3D_TOPIC, OCCUPANCY_TOPIC, OUTPUT_TYPES)

# DESIGN.md section 7: a late-joining navigation stack gets the last grid at once.
GRID_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)
OUTPUT_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
DIAGNOSTICS_QOS = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
INPUT_QOS = qos_profile_sensor_data  # best effort, volatile: what radar drivers publish
# odometry at 50-100 Hz: a second of it queued, none lost while the worker holds the lock
ODOM_QOS = QoSProfile(depth=50, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
DYNAMIC_QOS = QoSProfile(depth=5, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
# The QoS of every topic the node publishes (types: topics.OUTPUT_TYPES); RViz and Nav2 configs must match it.
PUBLISHED_QOS = {OCCUPANCY_TOPIC: GRID_QOS, HEIGHT_TOPIC: OUTPUT_QOS, OCCUPANCY_3D_TOPIC: OUTPUT_QOS,
                 BEV_SEG_TOPIC: OUTPUT_QOS, BEV_SEG_COLOR_TOPIC: OUTPUT_QOS, DYNAMIC_TOPIC: DYNAMIC_QOS,
                 DYNAMIC_GRID_TOPIC: DYNAMIC_QOS, DIAGNOSTICS_TOPIC: DIAGNOSTICS_QOS}
BEV_SEG_TOPICS = (BEV_SEG_TOPIC, BEV_SEG_COLOR_TOPIC)  # only a model with a BEV segmentation head has them
SUCCESS, FAILURE = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE
IDLE_WAIT_S = 30.0  # deactivate waits this long for the cloud in flight (a first CUDA call can be slow)


def message_class(type_name: str) -> type:
    """``"nav_msgs/msg/OccupancyGrid"`` -> the rclpy message class."""
    package, _, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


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


class OccupancyNode(LifecycleNode):
    """The occupancy node, a managed (lifecycle) node.

    ``predictor`` (tests, benchmarks) replaces loading the ``checkpoint`` parameter at configure.
    With ``autostart`` (the default) the constructor configures and activates, and a failed
    configure (missing/foreign checkpoint, a bad parameter value) raises :class:`RollsError`
    here; with ``autostart:=false`` the node waits unconfigured for the lifecycle services
    (``/occupancy_node/change_state``, ``get_state``), and a failed configure leaves it
    unconfigured with the reason logged, on /diagnostics and in :attr:`configure_error`.
    :attr:`finalized` completes when the node is shut down through its lifecycle.
    """

    def __init__(self, predictor: Any = None, **node_kwargs):
        super().__init__(NODE_NAME, **node_kwargs)
        from msg_adapters import rclpy_classes, rclpy_diagnostic_classes

        self._given_predictor = predictor
        self._classes, self._diag_classes = rclpy_classes(), rclpy_diagnostic_classes()
        self.pipeline: Any = None  # an OccupancyPipeline while configured (inactive or active)
        self.configure_error = ""  # why the last configure failed; "" after a successful one
        self._autostarting = False
        self._outputs: dict[str, Any] = {}  # topic -> lifecycle publisher, while active
        self._inputs: list[Any] = []  # subscriptions, while active
        try:
            for spec in PARAMS:
                try:
                    self.declare_parameter(spec.name, spec.default, _descriptor(spec))
                except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
                    # e.g. `-p threads:=0` or `-p threads:=two`: rclpy's own range / type check
                    raise RollsError(f"parameter {spec.name!r}: {exc}") from None
        except RollsError:
            self.destroy_node()
            raise
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

        from diagnostic_msgs.msg import DiagnosticArray

        # Diagnostics in every state: the lifecycle state and, while active, the pipeline's health.
        self._diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, PUBLISHED_QOS[DIAGNOSTICS_TOPIC])
        # Newest cloud wins: one slot, guarded by a condition the worker waits on.
        self._cv = threading.Condition()
        self._pending: tuple[Any, float] | None = None
        self._busy = False  # the worker holds a cloud (deactivate waits for it)
        self._stop = False
        self._worker = threading.Thread(target=self._work, name="rolls-inference", daemon=True)
        self._worker.start()
        self.create_timer(self.get_parameter("diagnostics_period").value, self._publish_diagnostics)
        self.finalized = Future()
        if self.get_parameter("autostart").value:
            self._autostart()

    def _autostart(self) -> None:
        self._autostarting = True  # the caller reports a failure (one "cannot start" line), not the node
        try:
            configured = self.trigger_configure() == SUCCESS
        finally:
            self._autostarting = False
        if not configured:
            self.destroy_node()
            raise RollsError(self.configure_error)
        if self.trigger_activate() != SUCCESS:
            self.destroy_node()
            raise RollsError("activate failed (see the log)")

    @property
    def lifecycle_state(self) -> str:
        """``unconfigured``, ``inactive``, ``active``, ``finalized`` (or a transition's label)."""
        return self._state_machine.current_state[1]

    def _log_input_notice(self, level: str, message: str) -> None:
        """The pipeline's once-only notices about the input (frame, zero stamp, range)."""
        if level == "warn":  # one call site per severity: rclpy refuses a severity change at one site
            self.get_logger().warning(message)
        else:
            self.get_logger().info(message)

    # ---- lifecycle --------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Check every parameter and load the model into a pipeline; FAILURE (unconfigured) with the reason."""
        from .pipeline import OccupancyPipeline
        from .predictor import load_predictor

        try:
            config = NodeConfig.from_values(self._declared_values())
            predictor = self._given_predictor if self._given_predictor is not None else load_predictor(config)
            pipeline = OccupancyPipeline(predictor, config, self._classes, self._diag_classes,
                                         log=self._log_input_notice)
        except Exception as exc:  # noqa: BLE001 - any failure leaves the node alive, unconfigured, saying why
            self.configure_error = str(exc) if isinstance(exc, RollsError) else f"{type(exc).__name__}: {exc}"
            if not self._autostarting:
                self.get_logger().error(f"configure failed, staying unconfigured: {self.configure_error}")
            return FAILURE
        self.pipeline, self.configure_error = pipeline, ""
        if not predictor.has_bev_seg:
            self.get_logger().info(f"model {predictor.model_id} has no BEV segmentation head: "
                                   f"{BEV_SEG_TOPIC} is not published")
        self.get_logger().info(
            f"model {predictor.model_id}: {config['input_topic']} ({config['radar_frame'] or 'any frame'}, sensor "
            f"{config['sensor']}) -> "
            f"{OCCUPANCY_TOPIC} in frame {predictor.grid.frame_id!r}, grid {predictor.grid.bev_shape} cells of "
            f"{predictor.grid.voxel_size[0]:g} m")
        return SUCCESS

    def published_topics(self) -> list[str]:
        """The topics the active node publishes besides /diagnostics (a BEV head adds its two)."""
        return [t for t in OUTPUT_TYPES if t != DIAGNOSTICS_TOPIC
                and (t not in BEV_SEG_TOPICS or self.pipeline.predictor.has_bev_seg)]

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Create the output publishers and the radar subscription: the node publishes from now on."""
        try:
            stats = self.pipeline.stats  # the no-input timeout and the rate count from this activation
            stats.use_clock(stats.clock)
            stats.last_arrival = None  # no subscription yet: no arrival can race this
            self._outputs = {topic: self.create_lifecycle_publisher(message_class(OUTPUT_TYPES[topic]), topic,
                                                                    PUBLISHED_QOS[topic])
                             for topic in self.published_topics()}
            ret = super().on_activate(state)  # enables the lifecycle publishers
            self._inputs = [self.create_subscription(message_class("sensor_msgs/msg/PointCloud2"),
                                                     self.pipeline.config["input_topic"], self._on_cloud, INPUT_QOS)]
            odom_topic = self.pipeline.config["odom_topic"]
            if odom_topic:  # the ego motion for the temporal input; without it the radar's Doppler
                self._inputs.append(self.create_subscription(message_class("nav_msgs/msg/Odometry"), odom_topic,
                                                             self.pipeline.add_odometry, ODOM_QOS))
        except Exception as exc:  # noqa: BLE001 - a failed activate leaves the node inactive, saying why
            self.get_logger().error(f"activate failed, staying inactive: {type(exc).__name__}: {exc}")
            self._stop_io()
            return FAILURE
        self.get_logger().info(f"active: {self.pipeline.config['input_topic']} -> "
                               + ", ".join(self._outputs))
        return ret

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop publishing and unsubscribe; the model stays loaded."""
        self._stop_io()
        self.get_logger().info("inactive: not subscribed, not publishing; the model stays loaded")
        return SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release the model and the pipeline (back to unconfigured)."""
        self.pipeline = None
        self.get_logger().info("unconfigured: the model is released")
        return SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """From any state: unsubscribe, stop publishing, release the model; completes :attr:`finalized`."""
        self._stop_io()
        self.pipeline = None
        if not self.finalized.done():
            self.finalized.set_result(state.label)
        self.get_logger().info(f"finalized (shut down from {state.label})")
        return SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """A transition raised: release everything and go back to unconfigured."""
        self._stop_io()
        self.pipeline = None
        return SUCCESS

    def _stop_io(self) -> None:
        """Unsubscribe, silence the publishers, let the cloud in flight finish, then destroy them."""
        for sub in self._inputs:
            self.destroy_subscription(sub)
        self._inputs = []
        for pub in self._outputs.values():
            pub.on_deactivate(None)  # a cloud still in the worker publishes nothing from here on
        deadline = time.monotonic() + IDLE_WAIT_S
        with self._cv:
            self._pending = None
            while self._busy and time.monotonic() < deadline:
                self._cv.wait(0.01)  # the worker clears _busy under this lock when it takes the next turn
        for pub in self._outputs.values():
            self.destroy_lifecycle_publisher(pub)
        self._outputs = {}

    # ---- parameters -------------------------------------------------------------------------
    def _param_value(self, name: str) -> Any:
        value = self.get_parameter(name).value
        return list(value) if SPECS[name].kind.startswith("float3") else value

    def _declared_values(self) -> dict:
        return {s.name: self._param_value(s.name) for s in PARAMS}

    def _changes(self, parameters) -> dict:
        return {p.name: (list(p.value) if p.name in SPECS and SPECS[p.name].kind.startswith("float3") else p.value)
                for p in parameters}

    def _validate_parameters(self, parameters) -> SetParametersResult:
        try:
            if self.pipeline is None:  # unconfigured: the values alone (configure checks the pose)
                NodeConfig.from_values({**self._declared_values(), **self._changes(parameters)})
            else:
                self.pipeline.check_pose(self.pipeline.config.replace(self._changes(parameters), running=True))
        except RollsError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters) -> None:
        if self.pipeline is not None:  # unconfigured: configure reads the parameters
            self.pipeline.apply_config(self.pipeline.config.replace(self._changes(parameters)))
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
                self._busy = False
                while self._pending is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                msg, arrived = self._pending
                self._pending = None
                self._busy = True
                pipeline, outputs = self.pipeline, self._outputs
            taken = time.perf_counter()
            published: dict[str, float] = {}

            def emit(topic: str, message: Any) -> None:
                if not self._stop:
                    outputs[topic].publish(message)
                    published[topic] = time.perf_counter()

            try:
                out = pipeline.process(msg, emit)
            except InputRejected as exc:
                log.warning(f"skipped a radar cloud ({exc.kind}): {exc}", throttle_duration_sec=2.0)
                continue
            except RollsError as exc:
                log.error(f"inference failed: {exc}", throttle_duration_sec=2.0)
                continue
            except Exception as exc:  # noqa: BLE001 - a bug must not kill the node; counted and visible
                pipeline.stats.error("internal", f"{type(exc).__name__}: {exc}")
                log.error(f"internal error on a radar cloud: {type(exc).__name__}: {exc}",
                          throttle_duration_sec=2.0)
                continue
            if OCCUPANCY_TOPIC in published:
                pipeline.stats.latency((published[OCCUPANCY_TOPIC] - arrived) * 1e3,
                                       out.timings["predict"], (taken - arrived) * 1e3)

    def _publish_diagnostics(self) -> None:
        now = self.get_clock().now().nanoseconds
        state, pipeline = self.lifecycle_state, self.pipeline
        if state == "active" and pipeline is not None:
            self._diag_pub.publish(pipeline.diagnostics(now, extra={"lifecycle_state": state}))
            return
        from .pipeline import DIAGNOSTIC_NAME

        model = str(pipeline.predictor.model_id) if pipeline is not None else ""
        if self.configure_error:
            level, message = ERROR, f"configure failed: {self.configure_error}"
        elif state == "inactive":
            level, message = WARN, f"inactive: model {model} loaded, not publishing (waiting for activate)"
        elif state == "unconfigured":
            level, message = WARN, "unconfigured: no model loaded (waiting for configure)"
        else:
            level, message = WARN, f"{state}: not publishing"
        self._diag_pub.publish(self._diag_classes.array(now, level, DIAGNOSTIC_NAME, message, model or NODE_NAME,
                                                        {"lifecycle_state": state, "model_id": model}, self._classes))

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
             "/diagnostics. A lifecycle node: autostart (default) configures and activates it; with",
             "-p autostart:=false it waits for /occupancy_node/change_state. Parameters (* = fixed once running):"]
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
        rclpy.spin_until_future_complete(node, node.finalized)  # the lifecycle's shutdown ends the process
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
