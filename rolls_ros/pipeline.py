"""The occupancy pipeline shared by the live node and offline replay (no rclpy here).

``OccupancyPipeline.process(cloud)`` runs decode -> transform -> predict -> build messages for
one radar ``sensor_msgs/PointCloud2`` (an rclpy or a rosbags message: msg_adapters duck-types
both) and returns the output messages of DESIGN.md section 7 built with one flavour of message
classes (``msg_adapters.rclpy_classes()`` for the node, ``rosbags_classes()`` for bag writing).
Because the node and ``rolls replay`` call the same object, a test of one is a test of the other.

Frames: the cloud is in the radar frame (``radar_frame`` parameter); the extrinsic
``radar_to_grid.xyz / .rpy`` maps it into the grid frame (``predictor.grid.frame_id``), in
which every output is expressed. Stamps: every output carries the input cloud's stamp.
"""
from __future__ import annotations

import math
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

import msg_adapters
from msg_adapters import AdapterError, pointcloud2_to_features
from rolls_core.eval.palette import PALETTE
from rolls_core.errors import RollsError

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


def rpy_to_matrix(rpy) -> np.ndarray:
    """``[3, 3]`` float64 rotation for roll, pitch, yaw (radians): R = Rz(yaw) Ry(pitch) Rx(roll),
    the fixed-axis XYZ convention of ROS (tf2 ``setRPY``)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def matrix_to_rpy(rotation: np.ndarray) -> list[float]:
    """Roll, pitch, yaw (radians) of a ``[3, 3]`` rotation, inverse of :func:`rpy_to_matrix`."""
    r = np.asarray(rotation, dtype=np.float64)
    pitch = -math.asin(max(-1.0, min(1.0, float(r[2, 0]))))
    return [math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])]


def quaternion_to_matrix(q) -> np.ndarray:
    """``[3, 3]`` rotation of a quaternion ``(x, y, z, w)`` (normalised first)."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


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
    """Counters and latency windows shown on /diagnostics (thread-safe)."""

    window: int = 1000
    counters: Counter = field(default_factory=Counter)
    errors: Counter = field(default_factory=Counter)
    last_error: str = ""

    def __post_init__(self):
        self._lock = threading.Lock()
        self.latency_ms: deque = deque(maxlen=self.window)  # end-to-end, set by the caller
        self.predict_ms: deque = deque(maxlen=self.window)
        self.outside_ms: deque = deque(maxlen=self.window)
        self.wait_ms: deque = deque(maxlen=self.window)  # arrival -> the worker takes the cloud
        self.arrivals: deque = deque(maxlen=self.window)  # monotonic seconds of received clouds

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    def error(self, kind: str, message: str) -> None:
        with self._lock:
            self.errors[kind] += 1
            self.last_error = message

    def arrival(self, t: float) -> None:
        with self._lock:
            self.counters["clouds_received"] += 1
            self.arrivals.append(t)

    def latency(self, total_ms: float, predict_ms: float, wait_ms: float = 0.0) -> None:
        """One published cloud: end-to-end ms, of which ``predict_ms`` in the Predictor and
        ``wait_ms`` waiting for the worker (busy with the previous cloud)."""
        with self._lock:
            self.wait_ms.append(wait_ms)
            self.latency_ms.append(total_ms)
            self.predict_ms.append(predict_ms)
            self.outside_ms.append(total_ms - predict_ms)

    def snapshot(self, now: float | None = None) -> dict:
        """Plain numbers: latency p50/p99 (ms), input rate (Hz over the last 5 s), counters."""
        with self._lock:
            lat, pred, out, wait = (np.asarray(d, dtype=np.float64) for d in (self.latency_ms, self.predict_ms,
                                                                               self.outside_ms, self.wait_ms))
            now = time.monotonic() if now is None else now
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
        return snap


class OccupancyPipeline:
    """decode -> transform -> predict -> build messages, for one radar cloud at a time.

    Args:
        predictor: a ``rolls_core.inference.Predictor`` (``grid``, ``model_id``, ``has_bev_seg``,
            ``set_radar_pose``, ``predict``).
        config: the node's parameters (:class:`~rolls_ros.params.NodeConfig`).
        classes: ``msg_adapters.MessageClasses`` to build output messages with.
        diag_classes: :class:`DiagnosticClasses` of the same flavour (for /diagnostics).
    """

    def __init__(self, predictor: Any, config: NodeConfig, classes: Any, diag_classes: "DiagnosticClasses"):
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
        self.apply_config(config)
        self._sync_predictor()

    # ---- configuration ----------------------------------------------------------------------
    def apply_config(self, config: NodeConfig) -> None:
        """Take new parameter values (run-time changes included; called from the executor thread
        while the worker may be mid-cloud). The frame transform is swapped as one tuple; the
        Predictor, which is not thread-safe, gets the new radar pose from the worker before its
        next cloud (:meth:`process`)."""
        xyz, rpy = config.extrinsic
        rotation = rpy_to_matrix(rpy).astype(np.float32)
        with self._config_lock:
            self.config = config
            # points are rows: p' = p R^T + t
            self._transform = (np.ascontiguousarray(rotation.T), np.asarray(xyz, dtype=np.float32))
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
        """PointCloud2 -> (``[N, 5]`` float32 x y z power doppler in the radar frame, stamp, dropped
        non-finite rows, also counted in :attr:`stats`). Raises :class:`InputRejected` naming the
        problem."""
        config = self.config
        try:
            header = cloud.header
            frame = str(header.frame_id)
            stamp = header.stamp
            n = int(cloud.height) * int(cloud.width)
        except (AttributeError, TypeError, ValueError) as exc:
            raise InputRejected("malformed", f"radar cloud is not a PointCloud2 ({exc})") from None
        expected = config["radar_frame"]
        if expected and frame != expected:
            raise InputRejected("wrong_frame", f"radar cloud in frame {frame!r}, expected {expected!r} "
                                               "(parameter radar_frame)")
        if n > config["max_points"]:  # checked before decoding: a 2M-point cloud costs nothing
            raise InputRejected("too_many_points", f"radar cloud ({frame!r}) has {n} points, more than "
                                                   f"max_points={config['max_points']}")
        try:
            feats = pointcloud2_to_features(cloud, aliases=self._aliases or None)
        except AdapterError as exc:
            raise InputRejected("bad_cloud", str(exc)) from None
        points = feats.features
        if feats.dropped_nonfinite:
            self.stats.count("nonfinite_points_dropped", feats.dropped_nonfinite)
        if points.shape[0] == 0:
            what = f"all {feats.dropped_nonfinite} points are NaN/Inf" if feats.dropped_nonfinite else "no points"
            raise InputRejected("empty", f"radar cloud ({frame!r}) has {what}")
        return points, stamp, feats.dropped_nonfinite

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
        counters and model id. Level: WARN while errors have been counted since the previous call."""
        snap = self.stats.snapshot()
        snap.update(extra or {})
        errors = snap["errors_total"]
        new_errors = errors - self._errors_at_last_diag
        self._errors_at_last_diag = errors
        if level is None:
            level = 1 if new_errors else 0
        message = (f"{new_errors} bad input(s) since last report; last: {snap['last_error']}" if new_errors
                   else "ok")
        values = {"model_id": str(getattr(self.predictor, "model_id", "")),
                  "grid_frame": self.grid.frame_id,
                  "bev_segmentation": "published" if self.predictor.has_bev_seg else "skipped: model has no BEV head",
                  **{k: v for k, v in snap.items() if k != "last_error"}}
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
