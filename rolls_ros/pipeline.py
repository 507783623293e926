"""The occupancy pipeline shared by the live node and offline replay (no rclpy here).

``OccupancyPipeline.process(cloud)`` runs decode -> transform -> predict -> build messages for
one radar ``sensor_msgs/PointCloud2`` (an rclpy or a rosbags message: msg_adapters duck-types
both) and returns the output messages of DESIGN.md section 7 built with one flavour of message
classes (``msg_adapters.rclpy_classes()`` for the node, ``rosbags_classes()`` for bag writing).
Because the node and ``rolls replay`` call the same object, a test of one is a test of the other.

Frames: the cloud is in the radar frame (``radar_frame`` parameter); the extrinsic
``radar_to_grid.xyz / .rpy`` is the radar's mounting pose in the ground-aligned base frame, given
to the Predictor (``set_radar_pose``), which converts it for a legacy sensor-frame grid; its
``to_grid`` maps the points into the grid frame (``predictor.grid.frame_id``: ``base_footprint``
by default), in which every output is expressed and published. Stamps: every output carries the input cloud's stamp, a zero
stamp too (tf2 reads 0 as "latest"; warned once). Power and Doppler are decoded through the
``sensor`` preset (:mod:`rolls_core.sensors`) onto the model's scale.

Temporal input: every decoded cloud goes through a :class:`rolls_core.temporal.TemporalInput`
(``temporal.*`` parameters; ``/odom`` through :meth:`OccupancyPipeline.add_odometry`). With
``temporal.k`` > 1 the model reads its K-scan cloud (the cost counts in the ``transform`` stage);
with k = 1 the model reads the decoded cloud itself and the moving detections are computed after
the grid is out (in ``build``), so the grid's latency is today's.

A full detection list: a cloud of ``detection_limit`` points or more (default: the sensor
preset's ``max_detections``) counts in ``clouds_saturated``; with ``obstacle.saturated_reach``
its grid is cut at the list's reach (:func:`rolls_core.sensors.saturated_reach`, from the
preset's ``detection_threshold``), counted in ``clouds_cut_at_reach`` and ``cells_cut_at_reach``
(apart from the shadow's ``cells_in_shadow``).
"""
from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass, replace
from functools import partial
from typing import Any, Callable

import numpy as np

import msg_adapters
from msg_adapters import AdapterError, DiagnosticClasses
from rolls_core.eval.palette import PALETTE
from rolls_core.errors import RollsError
from rolls_core.geometry import from_xyz_rpy
from rolls_core.sensors import load_sensor, range_warnings, reference_range, saturated_reach, sensor_fov
from rolls_core.temporal import TemporalInput, TemporalOutput, recorded_scans

from .health import PipelineStats, assess
from .params import NodeConfig
from .topics import BEV_SEG_COLOR_TOPIC, BEV_SEG_TOPIC, HEIGHT_TOPIC, OCCUPANCY_3D_TOPIC, OCCUPANCY_TOPIC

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
        blind: why the cloud held no usable point (then ``result`` is None and ``messages`` holds
            only an all-unknown OccupancyGrid), else "".
    """

    stamp_ns: int
    result: Any
    messages: dict[str, Any]
    timings: dict[str, float]
    blind: str = ""


class OccupancyPipeline:
    """decode -> transform -> predict -> build messages, for one radar cloud at a time.

    Args:
        predictor: a ``rolls_core.inference.Predictor`` (``grid``, ``model_id``, ``ckpt``,
            ``has_bev_seg``, ``check_radar_pose``, ``set_radar_pose``, ``to_grid``, ``predict``,
            ``finish_bev_seg``).
        config: the node's parameters (:class:`~rolls_ros.params.NodeConfig`).
        classes: ``msg_adapters.MessageClasses`` to build output messages with.
        diag_classes: ``msg_adapters.DiagnosticClasses`` of the same flavour (for /diagnostics).
        log: ``log(level, message)`` (level ``info`` or ``warn``) for the once-only notices about
            the input (its frame, a zero stamp, power or density far from the model's training
            range); default: one line on stderr.
    """

    def __init__(self, predictor: Any, config: NodeConfig, classes: Any, diag_classes: DiagnosticClasses,
                 log: Callable[[str, str], None] | None = None):
        self.predictor = predictor
        self.grid = predictor.grid
        vx, vy, _ = self.grid.voxel_size
        if abs(vx - vy) > 1e-9:  # OccupancyGrid has one resolution for both axes
            raise RollsError(f"grid of {predictor.model_id}: OccupancyGrid needs square cells, voxel size is "
                             f"{vx:g} x {vy:g} m")
        self.classes = classes
        self.diag_classes = diag_classes
        self._centres = self.grid.voxel_centers()  # [X, Y, Z, 3] float32, for /rolls/occupancy_3d
        self.stats = PipelineStats()
        self._config_lock = threading.Lock()
        self.config = config
        self._errors_at_last_diag = 0
        self.log = log or (lambda level, message: print(f"rolls: {level}: {message}", file=sys.stderr))
        self._noticed: set[str] = set()  # the once-only notices already given
        self._reference, self._reference_name = reference_range(predictor.ckpt.input_range)
        self.sensor = None
        # the model's own field of view; the sensor preset's azimuth and reach replace it (sensor_fov)
        self._model_fov = getattr(predictor, "model_fov", None)
        self._pending_fov = None
        self._temporal_lock = threading.Lock()  # the /odom callback and the worker share the buffers
        # the mount comes in _sync_predictor; a model with the age feature gets the age column
        temporal = dict(config.temporal)
        if temporal["k"] == 0:  # the K the checkpoint was trained for
            temporal["k"] = recorded_scans(predictor.ckpt)
        self.temporal = TemporalInput(self.grid, np.eye(4), with_age=bool(getattr(predictor, "age_feature", False)),
                                      **temporal)
        self.temporal_status: dict | None = None  # the last cloud's TemporalOutput.status
        self.apply_config(config)
        self._sync_predictor()

    # ---- configuration ----------------------------------------------------------------------
    def apply_config(self, config: NodeConfig) -> None:
        """Take new parameter values (run-time changes included; called from the executor thread
        while the worker may be mid-cloud). The Predictor, which is not thread-safe, gets the new
        radar pose from the worker before its next cloud (:meth:`process`). The ``sensor`` preset
        is loaded here (a bad name or YAML raises :class:`RollsError`); ``fields.power`` /
        ``fields.doppler`` override its fields; its azimuth and reach (or ``fov.azimuth_half`` /
        ``fov.max_range`` when set) make the field of view (:func:`rolls_core.sensors.sensor_fov`:
        unknown past the radar's range). ``detection_limit`` -1 takes the preset's
        ``max_detections``."""
        xyz, rpy = config.extrinsic
        same = self.sensor is not None and config["sensor"] == self.config["sensor"]
        sensor = self.sensor if same else load_sensor(config["sensor"])
        reach, half = config["fov.max_range"], config["fov.azimuth_half"]  # 0: the preset's
        seen = replace(sensor, **({"max_range_m": float(reach)} if reach > 0 else {}),
                       **({"azimuth_half_deg": float(half)} if half > 0 else {}))
        fov = sensor_fov(self._model_fov, seen) if self._model_fov is not None else None
        limit = int(config["detection_limit"])
        limit = (sensor.max_detections or 0) if limit < 0 else limit  # -1: the preset's; 0: not checked
        floor = sensor.detection_floor_db()  # the radar's own detection threshold, the model's scale
        with self._config_lock:
            self._pending_fov = fov
            self.config = config
            self.sensor = sensor
            self.stats.detection_limit = limit
            self._power_floor = floor
            self.temporal.elevation_sigma_deg = float(sensor.elevation_sigma_deg)  # the moving test's
            self.temporal.planar = bool(config["temporal.planar"] or sensor.doppler_planar)
            self._aliases = config.aliases
            self._pending_pose = (list(xyz), list(rpy))

    def check_pose(self, config: NodeConfig) -> None:
        """Raise :class:`RollsError` when the predictor would refuse ``config``'s radar pose (for
        example an obstacle band outside the grid), before the change is taken."""
        self.predictor.check_radar_pose(*config.extrinsic)

    def _sync_predictor(self) -> None:
        with self._config_lock:
            pose, self._pending_pose = self._pending_pose, None
            fov, self._pending_fov = self._pending_fov, None
        if fov is not None and fov != self.predictor.fov:
            self.predictor.set_field_of_view(fov)
            if fov != self._model_fov:  # say once why the grid ends where it does
                self._notice(f"fov {fov}", "info", f"field of view +-{fov.azimuth_half_deg:g} deg, "
                             f"{fov.min_range_m:g} to {fov.max_range_m:g} m (sensor {self.config['sensor']!r}, "
                             "fov.* parameters): /rolls/occupancy is -1 outside it")
        if pose is not None:
            self.predictor.set_radar_pose(*pose)
            grid_pose = self.predictor.radar_pose  # the radar in the grid frame (a legacy grid's differs)
            with self._temporal_lock:
                self.temporal.set_mount(from_xyz_rpy([*pose[0], *pose[1]]),
                                        from_xyz_rpy([*grid_pose.xyz, *grid_pose.rpy]),
                                        getattr(self.predictor, "visible", None))
        elif fov is not None:
            with self._temporal_lock:
                self.temporal.visible = getattr(self.predictor, "visible", None)

    def add_odometry(self, msg: Any) -> None:
        """One nav_msgs/Odometry (rclpy or rosbags; any thread, any arrival order) for the temporal input."""
        with self._temporal_lock:
            self.temporal.add_odometry(msg)

    def _temporal_step(self, points: np.ndarray, ns: int, defer_moving: bool = False) -> TemporalOutput:
        with self._temporal_lock:
            out = self.temporal.process(points, ns, defer_moving=defer_moving)
        self.temporal_status = out.status
        return out

    def _complete_temporal(self, out: TemporalOutput) -> TemporalOutput:
        """The moving points of a ``defer_moving`` step, after the grid is out."""
        with self._temporal_lock:
            return out.complete()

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
                                                "radar_to_grid must be this frame's mounting pose in the base frame)"))
        if ns == 0:
            self._notice("zero_stamp", "warn", f"radar cloud ({frame!r}) has a zero header stamp: the outputs keep it "
                         "(tf2 reads 0 as 'latest'), diagnostics rates use arrival time")
        if n > config["max_points"]:  # checked before decoding: a 2M-point cloud costs nothing
            raise InputRejected("too_many_points", f"radar cloud ({frame!r}) has {n} points, more than "
                                                   f"max_points={config['max_points']}")
        if 0 < self.stats.detection_limit <= n:  # the radar's list is full: /diagnostics judges how often
            self.stats.saturated()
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
        ns = stamp_ns(stamp)
        reach = self._saturated_reach(points, int(cloud.height) * int(cloud.width))
        if self.temporal.k > 1:  # the model reads the last k scans; this scan's moving points after the grid
            scans = self._temporal_step(points, ns, defer_moving=True)
            points, temporal = scans.points, partial(self._complete_temporal, scans)
        elif self.config["publish.dynamic"]:  # the model reads this scan: its moving points after the grid
            temporal = partial(self._temporal_step, points, ns)
        else:
            temporal = None
        points = self.predictor.to_grid(points)
        if not self.grid.in_bounds(points).any():
            return self.blind_output(stamp, f"radar cloud ({cloud.header.frame_id!r}): none of its {len(points)} "
                                            "points lies inside the grid (check radar_to_grid)", t0, emit)
        t2 = time.perf_counter()
        try:  # with a BEV head: occupancy first, the segmentation after the grid is out (build_messages)
            result = self.predictor.predict(points, bev_seg=False, reach_m=reach)
        except RollsError as exc:
            self.stats.error("predict", str(exc))
            raise
        t3 = time.perf_counter()
        messages = self.build_messages(result, stamp, emit, temporal)
        t4 = time.perf_counter()
        self.stats.count("clouds_processed")
        if result.reach_m is not None:
            self.stats.count("clouds_cut_at_reach")
        if result.ground_source:  # which ground the band stood on: "mount" or "frame"
            self.stats.count(f"ground_from_{result.ground_source}")
        unknown = result.obstacle_grid[result.visible] < 0  # -1 in view: the radar's shadow (obstacle.occlusion)
        self.stats.count("cells_visible", int(unknown.size))
        if result.reach_m is not None:  # and the cells a full detection list's reach cut, counted apart
            beyond = unknown & (self.predictor.cell_range()[result.visible] > result.reach_m)
            self.stats.count("cells_cut_at_reach", int(np.count_nonzero(beyond)))
            unknown &= ~beyond
        self.stats.count("cells_in_shadow", int(np.count_nonzero(unknown)))
        timings = {"decode": (t1 - t0) * 1e3, "transform": (t2 - t1) * 1e3, "predict": (t3 - t2) * 1e3,
                   "build": (t4 - t3) * 1e3, "total": (t4 - t0) * 1e3}
        return PipelineOutput(ns, result, messages, timings)

    def _saturated_reach(self, points: np.ndarray, reported: int) -> float | None:
        """The reach (m) the grid of a cloud of ``reported`` points that filled the radar's
        detection list is cut at (:func:`rolls_core.sensors.saturated_reach` over the cloud's
        decoded ``points [N, 5]``, the field of view's reach), or None: the list was not full,
        ``obstacle.saturated_reach`` is off, or the sensor preset gives no ``detection_threshold``."""
        limit, fov = self.stats.detection_limit, getattr(self.predictor, "fov", None)
        if not limit or reported < limit or fov is None or not self.config["obstacle.saturated_reach"]:
            return None
        return saturated_reach(points[:, 3], reported, limit, self._power_floor, fov.max_range_m)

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
        return PipelineOutput(stamp_ns(stamp), None, {OCCUPANCY_TOPIC: grid}, timings, blind=reason)

    def build_messages(self, result: Any, stamp: Any, emit: Callable[[str, Any], None] | None = None,
                       temporal: Callable[[], TemporalOutput] | None = None) -> dict[str, Any]:
        """The enabled output messages for one ``OccupancyResult``, all stamped ``stamp``.
        ``emit(topic, msg)`` is called as each is built, the OccupancyGrid first, so the node
        publishes the grid before paying for the other outputs; ``temporal()`` gives the cloud's
        :class:`~rolls_core.temporal.TemporalOutput` for /rolls/dynamic (with ``publish.dynamic``),
        called after the grid is out; a BEV segmentation that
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
        if temporal is not None:
            scans = temporal()
            if config["publish.dynamic"]:
                for topic, msg in self.temporal.build_messages(scans, header, c).items():
                    put(topic, msg)
        if self.predictor.has_bev_seg and result.bev_seg is None:  # deferred by process(): the grid is out
            t = time.perf_counter()
            result.bev_seg = self.predictor.finish_bev_seg()
            result.timings["bev_seg"] = (time.perf_counter() - t) * 1e3
        if self.predictor.has_bev_seg and result.bev_seg is not None:
            seg = np.asarray(result.bev_seg, dtype=np.uint8)
            put(BEV_SEG_TOPIC, msg_adapters.numpy_to_image(seg, "mono8", header, classes=c))
            put(BEV_SEG_COLOR_TOPIC, msg_adapters.numpy_to_image(
                BEV_PALETTE[np.minimum(seg, len(BEV_PALETTE) - 1)], "rgb8", header, classes=c))
        return out

    def temporal_values(self) -> dict:
        """The last cloud's temporal input for /diagnostics: ``temporal.mode`` (odom | doppler |
        single), ``temporal.k`` (scans used) of ``temporal.k_max``, ``temporal.ego_velocity``
        ("vx vy vz" m/s, radar frame), ``temporal.ego_source`` (odom | doppler | none),
        ``temporal.fallback`` (why odometry or Doppler was not used; "" when all was well),
        ``temporal.moving_points``, ``temporal.odom_topic``."""
        st = self.temporal_status
        values = {"temporal.k_max": self.temporal.k, "temporal.odom_topic": self.config["odom_topic"] or "(none)"}
        if st is None:
            return {**values, "temporal.mode": "single", "temporal.k": 1}
        ego = st["ego_velocity"]
        return {**values, "temporal.mode": st["mode"], "temporal.k": st["k"],
                "temporal.ego_velocity": "none" if ego is None else " ".join(f"{v:.3f}" for v in ego),
                "temporal.ego_source": st["ego_source"], "temporal.fallback": st["fallback"],
                "temporal.moving_points": "pending" if st["moving_points"] is None else st["moving_points"]}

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
        values = {"model_id": str(self.predictor.model_id),
                  "grid_frame": self.grid.frame_id,
                  "bev_segmentation": "published" if self.predictor.has_bev_seg else "skipped: model has no BEV head",
                  **{k: v for k, v in snap.items() if k not in ("last_error", "window.last_rejection")},
                  **self.temporal_values()}
        return self.diag_classes.array(stamp, level, DIAGNOSTIC_NAME, message, str(values["model_id"]),
                                       values, self.classes)
