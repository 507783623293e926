"""The occupancy pipeline shared by the live node and offline replay (no rclpy here).

``OccupancyPipeline.process(cloud)`` runs decode -> transform -> predict -> build messages for
one radar ``sensor_msgs/PointCloud2`` (an rclpy or a rosbags message: msg_adapters duck-types
both) and returns the output messages of DESIGN.md section 7 built with one flavour of message
classes (``msg_adapters.rclpy_classes()`` for the node, ``rosbags_classes()`` for bag writing).
Because the node and ``rolls replay`` call the same object, a test of one is a test of the other.

Frames: the cloud is in the radar frame (``radar_frame`` parameter); the extrinsic
``radar_to_grid.xyz / .rpy`` maps it into the grid frame (``predictor.grid.frame_id``), in
which every output is expressed. Stamps: every output carries the input cloud's stamp, a zero
stamp too (tf2 reads 0 as "latest"; warned once). Power and Doppler are decoded through the
``sensor`` preset (:mod:`rolls_core.sensors`) onto the model's scale.
"""
from __future__ import annotations

import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

import msg_adapters
from msg_adapters import AdapterError
from rolls_core.eval.palette import PALETTE
from rolls_core.errors import RollsError
from rolls_core.geometry import rpy_to_matrix
from rolls_core.sensors import load_sensor, range_warnings, reference_range

from .health import assess
from .params import NodeConfig

OCCUPANCY_TOPIC = "/rolls/occupancy"
HEIGHT_TOPIC = "/rolls/height"
OCCUPANCY_3D_TOPIC = "/rolls/occupancy_3d"
BEV_SEG_TOPIC = "/rolls/bev_segmentation"
DIAGNOSTICS_TOPIC = "/diagnostics"
DIAGNOSTIC_NAME = "rolls occupancy_node"

# x y z prob, float32: the layout of /rolls/occupancy_3d points.
OCC3D_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("prob", "<f4")])
# rgb8 colours of the semantic labels (DESIGN.md section 4), [256, 3]: the project's one palette
BEV_PALETTE = PALETTE


class InputRejected(RollsError):
    """A radar cloud the pipeline will not process; ``kind`` is a short counter name."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


def stamp_ns(stamp: Any) -> int:
    """Integer nanoseconds of a ``builtin_interfaces/Time``-like object."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


@dataclass
class PipelineOutput:
    """One processed cloud.

    Attributes:
        stamp_ns: the input cloud's stamp (ns), also on every output message.
        result: the Predictor's ``OccupancyResult`` (arrays in the grid frame).
        messages: output topic -> message (only the enabled outputs).
        timings: stage -> ms: ``decode``, ``transform``, ``predict``, ``build``, ``total``.
        num_points: radar points given to the predictor.
        blind: why the cloud held no usable point (then ``result`` is None and ``messages`` holds
            only an all-unknown OccupancyGrid), else "".
    """

    stamp_ns: int
    result: Any
    messages: dict[str, Any]
    timings: dict[str, float]
    num_points: int
    blind: str = ""


@dataclass
class PipelineStats:
    """Counters and latency windows shown on /diagnostics (thread-safe).

    Besides the totals, the events of the last ``window_s`` seconds of :attr:`clock` (received,
    dropped, rejected and published clouds, and the published clouds' latencies) feed the
    ``window.*`` values of :meth:`snapshot`, from which :func:`rolls_ros.health.assess` sets the
    /diagnostics level. ``clock``: seconds, ``time.monotonic`` in the node; offline replay uses
    bag time (:meth:`use_clock`). A ``blind`` error (a published all-unknown grid) is no rejection.
    """

    window: int = 1000
    counters: Counter = field(default_factory=Counter)
    errors: Counter = field(default_factory=Counter)
    last_error: str = ""
    window_s: float = 5.0
    clock: Callable[[], float] = time.monotonic

    def __post_init__(self):
        self._lock = threading.Lock()
        self.latency_ms: deque = deque(maxlen=self.window)  # end-to-end, set by the caller
        self.predict_ms: deque = deque(maxlen=self.window)
        self.outside_ms: deque = deque(maxlen=self.window)
        self.wait_ms: deque = deque(maxlen=self.window)  # arrival -> the worker takes the cloud
        self.arrivals: deque = deque(maxlen=self.window)  # monotonic seconds of received clouds
        # (clock s, value) of the recent events; bounded so that no snapshot for a while cannot grow them
        self._recent = {k: deque(maxlen=100 * self.window) for k in ("received", "dropped", "rejected", "published")}
        self.started = self.clock()
        self.last_arrival: float | None = None

    def use_clock(self, clock: Callable[[], float]) -> None:
        """Measure windows, rates and timeouts on ``clock`` (seconds) from now on."""
        with self._lock:
            self.clock = clock
            self.started = clock()

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n
            if name == "clouds_dropped":
                self._recent["dropped"].append((self.clock(), n))

    def error(self, kind: str, message: str) -> None:
        with self._lock:
            self.errors[kind] += 1
            self.last_error = message
            if kind != "blind":
                self._recent["rejected"].append((self.clock(), message))

    def arrival(self, t: float) -> None:
        with self._lock:
            self.counters["clouds_received"] += 1
            self.arrivals.append(t)
            self.last_arrival = t
            self._recent["received"].append((t, 1))

    def latency(self, total_ms: float, predict_ms: float, wait_ms: float = 0.0) -> None:
        """One published cloud: end-to-end ms, of which ``predict_ms`` in the Predictor and
        ``wait_ms`` waiting for the worker (busy with the previous cloud)."""
        with self._lock:
            self.wait_ms.append(wait_ms)
            self.latency_ms.append(total_ms)
            self.predict_ms.append(predict_ms)
            self.outside_ms.append(total_ms - predict_ms)
            self._recent["published"].append((self.clock(), total_ms))

    def _window(self, now: float) -> dict:
        """``window.*`` values over the last ``window_s`` s (caller holds the lock)."""
        for events in self._recent.values():
            while events and now - events[0][0] >= self.window_s:  # the window is (now - window_s, now]
                events.popleft()
        received = sum(n for _, n in self._recent["received"])
        dropped = sum(n for _, n in self._recent["dropped"])
        lat = np.asarray([ms for _, ms in self._recent["published"]], dtype=np.float64)
        span = min(self.window_s, now - self.started)
        return {
            "window.seconds": float(self.window_s), "window.received": int(received),
            "window.dropped": int(dropped), "window.rejected": len(self._recent["rejected"]),
            "window.published": int(lat.size),
            "window.drop_rate": dropped / received if received else 0.0,
            "window.rate_hz": received / span if span > 0 else 0.0,
            "window.latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else float("nan"),
            "window.last_rejection": self._recent["rejected"][-1][1] if self._recent["rejected"] else "",
            "seconds_since_start": float(now - self.started),
            "seconds_since_last_cloud": float(now - self.last_arrival) if self.last_arrival is not None
            else float("nan"),
        }

    def snapshot(self, now: float | None = None) -> dict:
        """Plain numbers: latency p50/p99 (ms), input rate (Hz over the last 5 s), counters, and
        the ``window.*`` values of the last ``window_s`` s (``now``: on :attr:`clock`)."""
        with self._lock:
            lat, pred, out, wait = (np.asarray(d, dtype=np.float64) for d in (self.latency_ms, self.predict_ms,
                                                                               self.outside_ms, self.wait_ms))
            now = self.clock() if now is None else now
            recent = [t for t in self.arrivals if now - t <= 5.0]
            rate = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) > 1 and recent[-1] > recent[0] \
                else 0.0
            snap = {
                "latency_p50_ms": float(np.median(lat)) if lat.size else float("nan"),
                "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else float("nan"),
                "predict_p50_ms": float(np.median(pred)) if pred.size else float("nan"),
                "outside_predictor_p50_ms": float(np.median(out)) if out.size else float("nan"),
                "queue_wait_p50_ms": float(np.median(wait)) if wait.size else float("nan"),
                "input_rate_hz": float(rate),
                "errors_total": int(sum(self.errors.values())),
                "last_error": self.last_error,
            }
            snap.update({k: int(v) for k, v in self.counters.items()})
            snap.update({f"errors.{k}": int(v) for k, v in self.errors.items()})
            snap.update(self._window(now))
        return snap


class OccupancyPipeline:
    """decode -> transform -> predict -> build messages, for one radar cloud at a time.

    Args:
        predictor: a ``rolls_core.inference.Predictor`` (``grid``, ``model_id``, ``has_bev_seg``,
            ``set_radar_pose``, ``predict``).
        config: the node's parameters (:class:`~rolls_ros.params.NodeConfig`).
        classes: ``msg_adapters.MessageClasses`` to build output messages with.
        diag_classes: :class:`DiagnosticClasses` of the same flavour (for /diagnostics).
        log: ``log(level, message)`` (level ``info`` or ``warn``) for the once-only notices about
            the input (its frame, a zero stamp, power or density far from the model's training
            range); default: one line on stderr.
    """

    def __init__(self, predictor: Any, config: NodeConfig, classes: Any, diag_classes: "DiagnosticClasses",
                 log: Callable[[str, str], None] | None = None):
        self.predictor = predictor
        self.grid = predictor.grid
        vx, vy, _ = self.grid.voxel_size
        if abs(vx - vy) > 1e-9:  # OccupancyGrid has one resolution for both axes
            raise RollsError(f"grid of {getattr(predictor, 'model_id', 'the model')}: OccupancyGrid needs square "
                             f"cells, voxel size is {vx:g} x {vy:g} m")
        self.classes = classes
        self.diag_classes = diag_classes
        self._centres = self.grid.voxel_centers()  # [X, Y, Z, 3] float32, for /rolls/occupancy_3d
        self.stats = PipelineStats()
        self._config_lock = threading.Lock()
        self.config = config
        self._errors_at_last_diag = 0
        self.log = log or (lambda level, message: print(f"rolls: {level}: {message}", file=sys.stderr))
        self._noticed: set[str] = set()  # the once-only notices already given
        ckpt = getattr(predictor, "ckpt", None)
        self._reference, self._reference_name = reference_range(getattr(ckpt, "input_range", None))
        self.sensor = None
        self.apply_config(config)
        self._sync_predictor()

    # ---- configuration ----------------------------------------------------------------------
    def apply_config(self, config: NodeConfig) -> None:
        """Take new parameter values (run-time changes included; called from the executor thread
        while the worker may be mid-cloud). The frame transform is swapped as one tuple; the
        Predictor, which is not thread-safe, gets the new radar pose from the worker before its
        next cloud (:meth:`process`). The ``sensor`` preset is loaded here (a bad name or YAML
        raises :class:`RollsError`); ``fields.power`` / ``fields.doppler`` override its fields."""
        xyz, rpy = config.extrinsic
        rotation = rpy_to_matrix(rpy).astype(np.float32)
        same = self.sensor is not None and config["sensor"] == self.config["sensor"]
        sensor = self.sensor if same else load_sensor(config["sensor"])
        with self._config_lock:
            self.config = config
            # points are rows: p' = p R^T + t
            self._transform = (np.ascontiguousarray(rotation.T), np.asarray(xyz, dtype=np.float32))
            self.sensor = sensor
            self._aliases = config.aliases
            self._pending_pose = (list(xyz), list(rpy))

    def check_pose(self, config: NodeConfig) -> None:
        """Raise :class:`RollsError` when the predictor would refuse ``config``'s radar pose (for
        example an obstacle band outside the grid), before the change is taken."""
        check = getattr(self.predictor, "check_radar_pose", None)
        if check is not None:  # stand-ins without it take any pose
            check(*config.extrinsic)

    def _sync_predictor(self) -> None:
        with self._config_lock:
            pose, self._pending_pose = self._pending_pose, None
        if pose is not None:
            self.predictor.set_radar_pose(*pose)

    # ---- stages -----------------------------------------------------------------------------
    def decode(self, cloud: Any) -> tuple[np.ndarray, Any, int]:
        """PointCloud2 -> (``[N, 5]`` float32 x y z power doppler in the radar frame, power and
        Doppler on the model's scale through the ``sensor`` preset; stamp; dropped rows: NaN/Inf
        or outside the preset's limits, also counted in :attr:`stats`). Raises
        :class:`InputRejected` naming the problem. Logs once: the first cloud's frame, a zero
        stamp, a cloud whose power or density lies far from the model's training range."""
        config = self.config
        try:
            header = cloud.header
            frame = str(header.frame_id)
            stamp = header.stamp
            ns = stamp_ns(stamp)
            n = int(cloud.height) * int(cloud.width)
        except (AttributeError, TypeError, ValueError) as exc:
            raise InputRejected("malformed", f"radar cloud is not a PointCloud2 ({exc})") from None
        expected = config["radar_frame"]
        if expected and frame != expected:
            raise InputRejected("wrong_frame", f"radar cloud in frame {frame!r}, expected {expected!r} "
                                               "(parameter radar_frame)")
        self._notice("frame", "info", f"first radar cloud: frame {frame!r}, {n} points, sensor preset "
                     f"{config['sensor']!r}" + ("" if expected else " (radar_frame is empty: any frame is accepted; "
                                                "radar_to_grid must be this frame's pose)"))
        if ns == 0:
            self._notice("zero_stamp", "warn", f"radar cloud ({frame!r}) has a zero header stamp: the outputs keep it "
                         "(tf2 reads 0 as 'latest'), diagnostics rates use arrival time")
        if n > config["max_points"]:  # checked before decoding: a 2M-point cloud costs nothing
            raise InputRejected("too_many_points", f"radar cloud ({frame!r}) has {n} points, more than "
                                                   f"max_points={config['max_points']}")
        try:
            feats = self.sensor.decode(cloud, aliases=self._aliases)
        except AdapterError as exc:
            raise InputRejected("bad_cloud", str(exc)) from None
        points = feats.features
        if feats.dropped_nonfinite:
            self.stats.count("nonfinite_points_dropped", feats.dropped_nonfinite)
        if feats.dropped_out_of_range:
            self.stats.count("out_of_range_points_dropped", feats.dropped_out_of_range)
        if points.shape[0] == 0:
            dropped = [f"{feats.dropped_nonfinite} NaN/Inf"] if feats.dropped_nonfinite else []
            if feats.dropped_out_of_range:
                lo, hi = self.sensor.power_range
                dropped.append(f"{feats.dropped_out_of_range} outside the limits of sensor preset "
                               f"{config['sensor']!r} (power {lo:g} to {hi:g})")
            what = "no usable point (" + ", ".join(dropped) + ")" if dropped else "no points"
            raise InputRejected("empty", f"radar cloud ({frame!r}) has {what}")
        self._check_input_range(cloud, feats, frame)
        return points, stamp, feats.dropped_nonfinite + feats.dropped_out_of_range

    def _check_input_range(self, cloud: Any, feats: Any, frame: str) -> None:
        """Warn once when a cloud has no power field, or its power or density lies far from the
        model's training range (:func:`rolls_core.sensors.range_warnings`)."""
        if not {"no_power", "power", "density"} - self._noticed:
            return
        no_power = "power" in feats.missing
        if no_power:
            tried = self._aliases.get("power", self.sensor.power_fields)
            self._notice("no_power", "warn", f"radar cloud ({frame!r}) has none of the power fields {list(tried)} "
                         f"(fields: {[f.name for f in cloud.fields]}): power is 0 for every point; set the sensor "
                         "parameter to your radar's preset or fields.power")
        power = feats.features[:, 3] if not no_power else feats.features[:0, 3]
        for kind, message in range_warnings(power, feats.features.shape[0], self._reference, self._reference_name,
                                            self.config["sensor"]).items():
            self._notice(kind, "warn", message)

    def _notice(self, key: str, level: str, message: str) -> None:
        """``log(level, message)`` the first time ``key`` comes up."""
        if key not in self._noticed:
            self._noticed.add(key)
            self.log(level, message)

    def transform(self, points: np.ndarray) -> np.ndarray:
        """``[N, 5]`` radar-frame features -> grid frame (xyz rotated + shifted; power and Doppler,
        a radial speed, are frame-independent scalars)."""
        rotation_t, translation = self._transform
        out = points.copy()
        out[:, :3] = points[:, :3] @ rotation_t + translation
        return out

    def process(self, cloud: Any, emit: Callable[[str, Any], None] | None = None) -> PipelineOutput:
        """Run one cloud end to end (``emit``: see :meth:`build_messages`). Raises
        :class:`InputRejected` for a cloud that cannot be decoded (counted in :attr:`stats`) and
        :class:`RollsError` if the predictor refuses the points. A blind cloud (no point left, or
        none inside the grid) publishes an all-unknown OccupancyGrid only (:meth:`blind_output`)."""
        t0 = time.perf_counter()
        try:
            points, stamp, _ = self.decode(cloud)
        except InputRejected as exc:
            if exc.kind == "empty":  # decoded, but nothing usable: unknown, never free
                return self.blind_output(cloud.header.stamp, str(exc), t0, emit)
            self.stats.error(exc.kind, str(exc))
            raise
        t1 = time.perf_counter()
        self._sync_predictor()
        points = self.transform(points)
        if not self.grid.in_bounds(points).any():
            return self.blind_output(stamp, f"radar cloud ({cloud.header.frame_id!r}): none of its {len(points)} "
                                            "points lies inside the grid (check radar_to_grid)", t0, emit)
        t2 = time.perf_counter()
        # with a BEV head: occupancy first, the segmentation after the grid is out (build_messages)
        deferred = bool(self.predictor.has_bev_seg) and hasattr(self.predictor, "finish_bev_seg")
        try:
            result = self.predictor.predict(points, bev_seg=False) if deferred else self.predictor.predict(points)
        except RollsError as exc:
            self.stats.error("predict", str(exc))
            raise
        t3 = time.perf_counter()
        messages = self.build_messages(result, stamp, emit)
        t4 = time.perf_counter()
        self.stats.count("clouds_processed")
        if getattr(result, "ground_source", None):  # which ground the band stood on: "mount" or "frame"
            self.stats.count(f"ground_from_{result.ground_source}")
        timings = {"decode": (t1 - t0) * 1e3, "transform": (t2 - t1) * 1e3, "predict": (t3 - t2) * 1e3,
                   "build": (t4 - t3) * 1e3, "total": (t4 - t0) * 1e3}
        return PipelineOutput(stamp_ns(stamp), result, messages, timings, int(points.shape[0]))

    def blind_output(self, stamp: Any, reason: str, t0: float,
                     emit: Callable[[str, Any], None] | None = None) -> PipelineOutput:
        """A cloud with no usable point: an OccupancyGrid of -1 (unknown) in every cell, and no
        other output; counted as ``blind_scans`` with ``reason`` as the last error."""
        self.stats.count("blind_scans")
        self.stats.error("blind", reason)
        c = self.classes
        grid = msg_adapters.numpy_to_occupancy_grid(np.full(self.grid.bev_shape, -1, np.int8), self.grid,
                                                    c.header(self.grid.frame_id, stamp), classes=c)
        if emit is not None:
            emit(OCCUPANCY_TOPIC, grid)
        total = (time.perf_counter() - t0) * 1e3
        timings = {"decode": total, "transform": 0.0, "predict": 0.0, "build": 0.0, "total": total}
        return PipelineOutput(stamp_ns(stamp), None, {OCCUPANCY_TOPIC: grid}, timings, 0, blind=reason)

    def build_messages(self, result: Any, stamp: Any, emit: Callable[[str, Any], None] | None = None
                       ) -> dict[str, Any]:
        """The enabled output messages for one ``OccupancyResult``, all stamped ``stamp``.
        ``emit(topic, msg)`` is called as each is built, the OccupancyGrid first, so the node
        publishes the grid before paying for the other outputs; a BEV segmentation that
        :meth:`process` deferred (``predict(..., bev_seg=False)``) is computed here, after the
        grid, height and 3D outputs are out."""
        c, config, grid = self.classes, self.config, self.grid
        header = c.header(grid.frame_id, stamp)
        out: dict[str, Any] = {}

        def put(topic: str, msg: Any) -> None:
            out[topic] = msg
            if emit is not None:
                emit(topic, msg)

        put(OCCUPANCY_TOPIC, msg_adapters.numpy_to_occupancy_grid(result.obstacle_grid, grid, header, classes=c))
        if config["publish.height"]:
            put(HEIGHT_TOPIC, msg_adapters.numpy_to_image(result.height_map, "32FC1", header, classes=c))
        if config["publish.occupancy_3d"]:
            put(OCCUPANCY_3D_TOPIC, msg_adapters.numpy_to_pointcloud2(self.occupied_voxels(
                result.occupancy, config["occupancy_3d.threshold"], config["occupancy_3d.max_points"]),
                header, classes=c))
        if self.predictor.has_bev_seg and getattr(result, "bev_seg", None) is None \
                and hasattr(self.predictor, "finish_bev_seg"):  # deferred by process(): the grid is out
            t = time.perf_counter()
            result.bev_seg = self.predictor.finish_bev_seg()
            result.timings["bev_seg"] = (time.perf_counter() - t) * 1e3
        if self.predictor.has_bev_seg and getattr(result, "bev_seg", None) is not None:
            seg = np.asarray(result.bev_seg, dtype=np.uint8)
            put(BEV_SEG_TOPIC, msg_adapters.numpy_to_image(seg, "mono8", header, classes=c))
            put(BEV_SEG_TOPIC + "/color", msg_adapters.numpy_to_image(
                BEV_PALETTE[np.minimum(seg, len(BEV_PALETTE) - 1)], "rgb8", header, classes=c))
        return out

    def occupied_voxels(self, occupancy: np.ndarray, threshold: float, max_points: int | None = None
                        ) -> np.ndarray:
        """``[M]`` OCC3D_DTYPE: centres (grid frame, m) and probability of voxels with p >= threshold,
        in grid order. Beyond ``max_points`` only the most probable are kept; the others are counted
        in :attr:`stats` as ``occupancy_3d_voxels_cut``."""
        prob = occupancy.reshape(-1)
        idx = np.flatnonzero(prob >= threshold)
        if max_points is not None and idx.size > max_points:
            cut = idx.size - int(max_points)
            idx = np.sort(idx[np.argpartition(prob[idx], cut)[cut:]])  # the max_points largest, grid order
            self.stats.count("occupancy_3d_voxels_cut", cut)
        pts = np.empty(idx.size, dtype=OCC3D_DTYPE)
        centres = self._centres.reshape(-1, 3)[idx]  # one gather from the precomputed [X, Y, Z, 3] centres
        pts["x"], pts["y"], pts["z"] = centres[:, 0], centres[:, 1], centres[:, 2]
        pts["prob"] = prob[idx]
        return pts

    # ---- diagnostics -----------------------------------------------------------------------
    def diagnostics(self, stamp: Any, extra: dict | None = None, level: int | None = None) -> Any:
        """``diagnostic_msgs/DiagnosticArray`` with the latency p50/p99, drops, input rate, error
        counters, the ``window.*`` values and model id. Level and message: :func:`rolls_ros.health.assess`
        over the last ``diagnostics.window`` s (``level`` overrides the level)."""
        self.stats.window_s = float(self.config["diagnostics.window"])
        snap = self.stats.snapshot()
        snap.update(extra or {})
        errors = snap["errors_total"]
        new_errors = errors - self._errors_at_last_diag
        self._errors_at_last_diag = errors
        assessed, message = assess(snap, self.config, new_errors)
        level = assessed if level is None else level
        values = {"model_id": str(getattr(self.predictor, "model_id", "")),
                  "grid_frame": self.grid.frame_id,
                  "bev_segmentation": "published" if self.predictor.has_bev_seg else "skipped: model has no BEV head",
                  **{k: v for k, v in snap.items() if k not in ("last_error", "window.last_rejection")}}
        return self.diag_classes.array(stamp, level, DIAGNOSTIC_NAME, message, str(values["model_id"]),
                                       values, self.classes)


@dataclass(frozen=True)
class DiagnosticClasses:
    """diagnostic_msgs classes of one flavour (rclpy or rosbags); ``level_as_bytes`` for rclpy,
    whose ``byte`` fields take ``bytes``."""

    DiagnosticArray: Any
    DiagnosticStatus: Any
    KeyValue: Any
    level_as_bytes: bool

    def array(self, stamp: Any, level: int, name: str, message: str, hardware_id: str, values: dict,
              classes: Any) -> Any:
        kvs = [self.KeyValue(key=str(k), value=_fmt(v)) for k, v in values.items()]
        lvl = bytes([level]) if self.level_as_bytes else int(level)
        status = self.DiagnosticStatus(level=lvl, name=name, message=message, hardware_id=hardware_id, values=kvs)
        return self.DiagnosticArray(header=classes.header("", stamp), status=[status])


def _fmt(v: Any) -> str:
    return f"{v:.3f}" if isinstance(v, float) else str(v)


def rclpy_diagnostic_classes() -> DiagnosticClasses:
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    return DiagnosticClasses(DiagnosticArray, DiagnosticStatus, KeyValue, level_as_bytes=True)


def rosbags_diagnostic_classes(typestore: Any) -> DiagnosticClasses:
    t = typestore.types
    return DiagnosticClasses(t["diagnostic_msgs/msg/DiagnosticArray"], t["diagnostic_msgs/msg/DiagnosticStatus"],
                             t["diagnostic_msgs/msg/KeyValue"], level_as_bytes=False)


def load_predictor(config: NodeConfig) -> Any:
    """The Predictor named by the ``checkpoint``/``device``/``threads`` parameters (empty checkpoint:
    the bundled default). Raises :class:`RollsError` for a missing or foreign checkpoint."""
    try:
        import torch

        from rolls_core.inference import Predictor
    except ImportError as exc:  # a broken install: say so in one line rather than a traceback
        raise RollsError(f"the inference module cannot be imported ({exc})") from exc
    return Predictor.from_checkpoint(config["checkpoint"] or None, device=resolve_device(config["device"], torch),
                                     threads=config["threads"], obstacle=config.obstacle)


def resolve_device(device: str, torch: Any) -> str:
    """``auto`` -> ``cuda`` when a GPU is usable, else ``cpu``; ``cuda`` without one is an error."""
    has_cuda = bool(torch.cuda.is_available())
    if device == "auto":
        return "cuda" if has_cuda else "cpu"
    if device == "cuda" and not has_cuda:
        raise RollsError("parameter 'device': cuda requested but torch sees no CUDA device "
                         f"(torch {torch.__version__}); use cpu or auto")
    return device
