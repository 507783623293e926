"""``rolls replay``: run the node's pipeline over a bag, offline or live over DDS.

    rolls replay --bag IN --out OUT [--checkpoint CKPT] [--params YAML] [--extrinsic-from-bag]
                 [--scans K] [--odom-topic /odom | --no-odom]
    rolls replay --bag IN --live [--rate 1.0] [--out OUT]

Offline (default): no DDS and no rclpy. Every radar cloud of the bag goes through the same
:class:`~rolls_ros.pipeline.OccupancyPipeline` as the live node (none is dropped), and the
node's output topics are written into a new rosbag2 ``OUT`` (temp name, then rename), each
message at its input cloud's stamp; then a latency summary per stage is printed. ``--scans K``
sets ``temporal.k`` (default: the checkpoint's recorded K, else 1); the bag's ``/odom`` (or
``--odom-topic``) is read in stamp order with the radar clouds and feeds the temporal input, as
the node's subscription does (``--no-odom``: the radar's Doppler alone).

``--live`` plays the bag's radar topic over DDS at the recorded rate (like ``ros2 bag play``)
for a running ``occupancy_node``; with ``--out`` it also records the node's outputs into a bag
(at their header stamps, i.e. the input stamps), which is what ``scripts/demo.py`` does.
"""
from __future__ import annotations

import argparse
import math
import os
import shutil
import struct
import sys
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from rolls_core.atomic import replace_dir
from rolls_core.errors import RollsError
from rolls_core.grid import BASE_FRAME

from .params import NodeConfig, default_params_file, load_params_file
from .topics import DIAGNOSTICS_TOPIC, OCCUPANCY_TOPIC, OUTPUT_TYPES

HELP = "run the node's pipeline over a bag (offline or --live over DDS)"  # rolls --help (rolls.commands entry point)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bag", required=True, type=Path, help="input bag (rosbag2 directory / .mcap, or ROS1 .bag)")
    parser.add_argument("--out", type=Path, help="output rosbag2 with the node's topics (required offline)")
    parser.add_argument("--checkpoint", help="model checkpoint (default: the params file's, else the bundled model)")
    parser.add_argument("--params", type=Path, help="node parameter file (default: params/occupancy_node.yaml)")
    parser.add_argument("--topic", help="radar topic in the bag (default: the input_topic parameter)")
    parser.add_argument("--sensor", help="radar sensor preset (sim, ti_iwr6843, conti_ars548, oculii_eagle, "
                                         "zf_frgen21) or a preset YAML (default: the sensor parameter)")
    parser.add_argument("--extrinsic-from-bag", action="store_true",
                        help="take radar_to_grid (the radar's pose in the base frame) from the bag's /tf_static "
                             "instead of the params file")
    parser.add_argument("--scans", type=int, metavar="K",
                        help="radar scans per model input, 1..8 (the temporal.k parameter; default: the "
                             "checkpoint's recorded K, else 1)")
    odom = parser.add_mutually_exclusive_group()
    odom.add_argument("--odom-topic", help="nav_msgs/Odometry topic in the bag for the ego motion (default: the "
                                           "odom_topic parameter, else /odom when the bag has it)")
    odom.add_argument("--no-odom", action="store_true", help="ignore the bag's odometry: the ego motion from the "
                                                             "radar's Doppler alone")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="output storage (mcap)")
    parser.add_argument("--live", action="store_true", help="play the radar topic over DDS for a running node")
    parser.add_argument("--rate", type=float, default=1.0, help="--live: playback speed factor (1.0 = recorded)")
    parser.add_argument("--domain-id", type=int, help="--live: ROS domain (default: ROS_DOMAIN_ID)")
    parser.add_argument("--record-wait", type=float, default=3.0,
                        help="--live --out: seconds to keep recording after the last cloud")


def run(args: argparse.Namespace) -> int:
    if not args.bag.exists():
        raise RollsError(f"{args.bag}: no such bag")
    config = load_config(args.params, args.checkpoint)
    if args.sensor:
        if args.live:
            raise RollsError("--sensor is for offline replay; a live node takes the sensor parameter")
        from rolls_core.sensors import load_sensor

        load_sensor(args.sensor)  # a bad preset fails before the model loads
        config = config.replace({"sensor": args.sensor})
    elif not args.live and config["sensor"] == "sim":
        from rolls_core.sensors import bag_sensor

        named = bag_sensor(args.bag)  # a `rolls simulate --radar` bag names the preset that decodes it
        if named:
            config = config.replace({"sensor": named})
    topic = args.topic or config["input_topic"]
    if args.live:
        if not (args.rate > 0 and math.isfinite(args.rate)):
            raise RollsError(f"--rate must be a positive number, got {args.rate}")
        if args.extrinsic_from_bag:
            raise RollsError("--extrinsic-from-bag is for offline replay; a live node takes radar_to_grid parameters")
        summary = play_live(args.bag, topic, rate=args.rate, record_out=args.out, record_wait=args.record_wait,
                            domain_id=args.domain_id)
        print(f"played {summary['published']} radar clouds on {topic} over {summary['wall_s']:.1f} s"
              + (f"; recorded {summary['recorded']} messages into {args.out}" if args.out else ""))
        return 0
    if args.out is None:
        raise RollsError("--out is required for offline replay (or give --live)")
    from .predictor import load_predictor

    predictor = load_predictor(config)
    if args.extrinsic_from_bag:
        config = with_bag_extrinsic(config, args.bag, topic, base_frame(predictor.grid))
    config = with_temporal(config, args.bag, predictor, args.scans, args.odom_topic, args.no_odom)
    summary = replay_offline(args.bag, args.out, config, topic, predictor=predictor, storage=args.storage,
                             progress=True)
    print(format_summary(summary))
    return 0


# ---- configuration ------------------------------------------------------------------------------
def load_config(params: Path | None, checkpoint: str | None = None) -> NodeConfig:
    """The node's parameters from ``params`` (default: the shipped params file), ``checkpoint``
    overriding the file's."""
    path = params or default_params_file()
    config = load_params_file(path) if path is not None else NodeConfig()
    return config.replace({"checkpoint": str(checkpoint)}) if checkpoint else config


def with_temporal(config: NodeConfig, bag: Path, predictor: Any, scans: int | None = None,
                  odom_topic: str | None = None, no_odom: bool = False) -> NodeConfig:
    """``config`` with ``temporal.k`` = ``scans`` (None: the checkpoint's recorded K,
    :func:`rolls_core.temporal.recorded_scans`) and ``odom_topic``: the given one, "" with
    ``no_odom``, else the parameter's, else ``/odom`` when ``bag`` has it."""
    from rolls_core.temporal import recorded_scans

    k = recorded_scans(predictor.ckpt) if scans is None else scans
    if no_odom:
        odom_topic = ""
    elif odom_topic is None:
        odom_topic = config["odom_topic"] or ("/odom" if "/odom" in bag_topic_types(bag) else "")
    try:
        return config.replace({"temporal.k": k, "odom_topic": odom_topic})
    except RollsError as exc:
        raise RollsError(f"--scans {k}: {exc}") from None


def bag_topic_types(bag: Path) -> dict[str, str]:
    """Topic -> message type of ``bag``."""
    reader = _open_reader(bag)
    try:
        return {c.topic: c.msgtype for c in reader.connections}
    finally:
        reader.close()


def _open_reader(bag: Path):
    """An open reader of ``bag``; a damaged rosbag2 gives what it still holds
    (:class:`rolls_core.data.recovery.BagReader`, whose ``recovery`` says what)."""
    from rolls_core.data.recovery import BagReader

    reader = BagReader(bag)
    reader.open()
    return reader


def radar_messages(bag: Path, topic: str, state: dict | None = None) -> Iterator[tuple[int, bytes, Any]]:
    """``(bag timestamp ns, raw CDR bytes, rosbags PointCloud2)`` of ``topic``, in bag order; the
    message is None for bytes that do not deserialize (``state["error"]`` then says why).
    ``state["recovery"]``: what a damaged bag gave (None for a healthy one), set once opened."""
    for _, timestamp, raw, msg in bag_messages(bag, topic, state):
        yield timestamp, raw, msg


def bag_messages(bag: Path, topic: str, state: dict | None = None, odom_topic: str = ""
                 ) -> Iterator[tuple[str, int, bytes, Any]]:
    """``(topic, bag timestamp ns, raw CDR bytes, rosbags message)`` of the radar ``topic`` and,
    when given, the nav_msgs/Odometry ``odom_topic``, interleaved in bag order (as a live node
    receives them); otherwise as :func:`radar_messages`."""
    state = {} if state is None else state
    reader = _open_reader(bag)
    state["recovery"] = reader.recovery
    try:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            raise RollsError(f"{bag}: no topic {topic!r} (topics: {sorted({c.topic for c in reader.connections})})")
        if conns[0].msgtype != "sensor_msgs/msg/PointCloud2":
            raise RollsError(f"{bag}: {topic} is {conns[0].msgtype}, expected sensor_msgs/msg/PointCloud2")
        if odom_topic:
            odom = [c for c in reader.connections if c.topic == odom_topic]
            if not odom:
                raise RollsError(f"{bag}: no odometry topic {odom_topic!r} (topics: "
                                 f"{sorted({c.topic for c in reader.connections})}); give --odom-topic or --no-odom")
            if odom[0].msgtype != "nav_msgs/msg/Odometry":
                raise RollsError(f"{bag}: {odom_topic} is {odom[0].msgtype}, expected nav_msgs/msg/Odometry")
            conns += odom
        for conn, timestamp, raw in reader.messages(connections=conns):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as exc:  # noqa: BLE001 - rosbags raises many types for bytes that are no message
                msg, state["error"] = None, f"cannot deserialize ({type(exc).__name__}: {exc})"
            yield conn.topic, timestamp, bytes(raw), msg
    finally:
        reader.close()


def bag_extrinsic(bag: Path, source_frame: str, target_frame: str) -> tuple[list[float], list[float]]:
    """Pose of ``source_frame`` in ``target_frame`` from the bag's ``/tf_static``, as
    ``(xyz metres, rpy radians)``; the two frames must be connected in the tf tree."""
    from rolls_core.data.bags import static_transforms
    from rolls_core.geometry import to_xyz_rpy

    tf = static_transforms(bag)
    t = tf.lookup(target_frame, source_frame)
    if t is None:
        raise RollsError(f"{bag}: /tf_static does not connect {source_frame!r} and {target_frame!r} "
                         f"(frames: {tf.frames})")
    return to_xyz_rpy(t)


def base_frame(grid: Any) -> str:
    """The ground-aligned base frame ``radar_to_grid`` is given in: a ground-aligned grid's own
    frame, else (a legacy sensor-frame grid) ``base_footprint``."""
    return grid.frame_id if grid.ground_aligned else BASE_FRAME


def with_bag_extrinsic(config: NodeConfig, bag: Path, topic: str, base: str) -> NodeConfig:
    """``config`` with ``radar_to_grid`` taken from the bag's ``/tf_static``: the pose of the radar
    frame (the ``radar_frame`` parameter, else the first cloud's frame_id) in the base frame
    ``base`` (:func:`base_frame`)."""
    radar_frame = config["radar_frame"]
    if not radar_frame:
        first = next((m for _, _, m in radar_messages(bag, topic) if m is not None), None)
        if first is None:
            raise RollsError(f"{bag}: no readable radar cloud on {topic} to take the radar frame from")
        radar_frame = first.header.frame_id
    xyz, rpy = bag_extrinsic(bag, radar_frame, base)
    return config.replace({"radar_to_grid.xyz": xyz, "radar_to_grid.rpy": rpy})


# ---- writing bags -------------------------------------------------------------------------------
class BagRecorder:
    """A new rosbag2 written under a temporary name and renamed to ``out`` by :meth:`commit`
    (:meth:`abort` removes it): never a half-written bag at ``out``."""

    def __init__(self, out: Path, typestore: Any, storage: str = "mcap"):
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.out = Path(out)
        if self.out.exists():
            raise RollsError(f"{self.out}: exists already; remove it or choose another --out")
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = self.out.with_name(f".{self.out.name}.tmp-{os.getpid()}")
        shutil.rmtree(self.tmp, ignore_errors=True)
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self.typestore = typestore
        self.writer = Writer(self.tmp, version=9, storage_plugin=plugin)
        self.writer.open()
        self.connections: dict[str, Any] = {}
        self.count = 0

    def write_raw(self, topic: str, msgtype: str, timestamp_ns: int, raw: bytes) -> None:
        conn = self.connections.get(topic)
        if conn is None:
            conn = self.connections[topic] = self.writer.add_connection(topic, msgtype, typestore=self.typestore)
        self.writer.write(conn, int(timestamp_ns), raw)
        self.count += 1

    def write(self, topic: str, msg: Any, timestamp_ns: int) -> None:
        msgtype = msg.__msgtype__
        self.write_raw(topic, msgtype, timestamp_ns, self.typestore.serialize_cdr(msg, msgtype))

    def commit(self) -> None:
        self.writer.close()
        replace_dir(self.tmp, self.out)

    def abort(self) -> None:
        try:
            self.writer.close()
        except Exception:  # noqa: BLE001 - already failing; the temp dir goes either way
            pass
        shutil.rmtree(self.tmp, ignore_errors=True)


# ---- offline replay -----------------------------------------------------------------------------
def replay_offline(bag: Path, out: Path, config: NodeConfig, topic: str | None = None, predictor: Any = None,
                   storage: str = "mcap", progress: bool = False, diagnostics_period_s: float | None = None) -> dict:
    """Every radar cloud of ``bag`` through the pipeline; the outputs into the new bag ``out``.

    Returns the latency summary: ``frames``, ``rejected`` (kind -> count), ``skipped`` (one dict
    per cloud that gave no output: ``topic``, ``index`` in the topic, ``stamp_ns``, ``reason``),
    ``recovery`` (what a damaged bag gave, or None), ``radar_clouds`` (read from the bag),
    ``temporal`` (``k``, ``odom_topic``, ``odometry`` messages read, ``modes``: scans per mode) and per
    stage (``decode``, ``transform``, ``predict``, ``build``, ``total``) ``{"p50_ms", "p99_ms"}``.
    A bad cloud is skipped and the replay goes on; it fails only when no cloud gave an output.
    /diagnostics is written once per ``diagnostics_period_s`` of bag time (default: the
    parameter) and after the last cloud; its windows and rates run on bag time.
    """
    from msg_adapters import rosbags_classes, rosbags_diagnostic_classes

    from .pipeline import InputRejected, OccupancyPipeline
    from .predictor import load_predictor

    topic = topic or config["input_topic"]
    classes = rosbags_classes()
    predictor = predictor if predictor is not None else load_predictor(config)
    pipeline = OccupancyPipeline(predictor, config, classes, rosbags_diagnostic_classes(classes.typestore))
    period_ns = int((diagnostics_period_s or config["diagnostics_period"]) * 1e9)
    state: dict = {}
    odom_topic = config["odom_topic"]
    messages = bag_messages(bag, topic, state, odom_topic)
    recorder = BagRecorder(out, classes.typestore, storage)
    timings: dict[str, list[float]] = {}
    skipped: list[dict] = []
    modes: dict[str, int] = {}
    bag_time = [0.0]  # s: the clock of the diagnostics windows
    last_diag, last_stamp, frames, index, odometry = None, 0, 0, -1, 0
    try:
        for topic_in, timestamp, _, cloud in messages:
            if topic_in != topic:  # odometry: into the temporal input's buffer, as the node's callback
                if cloud is not None:
                    pipeline.add_odometry(cloud)
                    odometry += 1
                continue
            index += 1
            bag_time[0] = timestamp / 1e9
            if index == 0:
                pipeline.stats.use_clock(lambda: bag_time[0])
            pipeline.stats.arrival(bag_time[0])
            try:
                if cloud is None:
                    raise InputRejected("malformed", state["error"])
                output = pipeline.process(cloud)
            except InputRejected as exc:
                reason = f"{exc.kind}: {exc}"
            except RollsError as exc:
                reason = f"predict: {exc}"
            except Exception as exc:  # noqa: BLE001 - as in the node: one cloud's failure must not end the replay
                pipeline.stats.error("internal", f"{type(exc).__name__}: {exc}")
                reason = f"internal: {type(exc).__name__}: {exc}"
            else:
                reason = None
            if reason is not None:
                stamp = _header_ns(cloud, timestamp)
                skipped.append({"topic": topic, "index": index, "stamp_ns": stamp, "reason": reason})
                continue
            for topic_name, msg in output.messages.items():
                recorder.write(topic_name, msg, output.stamp_ns)
            for k, v in output.timings.items():
                timings.setdefault(k, []).append(v)
            pipeline.stats.latency(output.timings["total"], output.timings["predict"])
            mode = pipeline.temporal_status["mode"] if pipeline.temporal_status else "single"
            modes[mode] = modes.get(mode, 0) + 1
            last_stamp = output.stamp_ns
            frames += 1
            if last_diag is None or output.stamp_ns - last_diag >= period_ns:
                recorder.write(DIAGNOSTICS_TOPIC, pipeline.diagnostics(output.stamp_ns), output.stamp_ns)
                last_diag = output.stamp_ns
            if progress and frames % 20 == 0:
                print(f"rolls replay: {frames} clouds", file=sys.stderr)
        if frames == 0:
            why = f"; first: #{skipped[0]['index']}: {skipped[0]['reason']}" if skipped else ""
            raise RollsError(f"{bag}: none of the {index + 1} radar clouds on {topic} could be processed{why}")
        recorder.write(DIAGNOSTICS_TOPIC, pipeline.diagnostics(last_stamp), last_stamp)
        recorder.commit()
    except BaseException:
        recorder.abort()
        raise
    finally:
        messages.close()
    snap = pipeline.stats.snapshot()
    return {"bag": str(bag), "out": str(out), "frames": frames, "model_id": str(predictor.model_id),
            "radar_clouds": index + 1, "skipped": skipped, "recovery": state.get("recovery"),
            "temporal": {"k": config["temporal.k"], "odom_topic": odom_topic, "odometry": odometry, "modes": modes},
            "rejected": {k.split(".", 1)[1]: v for k, v in snap.items() if k.startswith("errors.")},
            "shadow_share": snap.get("shadow_share"),
            "saturated": {"clouds": snap.get("clouds_saturated", 0), "detection_limit": snap["detection_limit"]},
            "stages": {k: {"p50_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99))}
                       for k, v in timings.items()}}


def _header_ns(cloud: Any, fallback: int) -> int:
    """The header stamp (ns) of a cloud, or ``fallback`` (the bag time) when it has none."""
    from .pipeline import stamp_ns

    try:
        return stamp_ns(cloud.header.stamp)
    except (AttributeError, TypeError, ValueError):
        return int(fallback)


def format_summary(summary: dict, max_skipped: int = 20) -> str:
    """The replay's summary: frames, the recovery of a damaged bag, each skipped cloud on a line
    (the first ``max_skipped``), latency per stage."""
    from rolls_core.data.bags import format_skipped
    from rolls_core.data.recovery import format_recovery

    lines = [f"replayed {summary['frames']} of {summary['radar_clouds']} radar clouds of {summary['bag']} with model "
             f"{summary['model_id']} -> {summary['out']}"]
    if summary.get("recovery"):
        lines.append("recovery: " + format_recovery(summary["recovery"]))
    skipped = summary.get("skipped", [])
    lines.extend(format_skipped(e) for e in skipped[:max_skipped])
    if len(skipped) > max_skipped:
        lines.append(f"... and {len(skipped) - max_skipped} more skipped clouds")
    t = summary.get("temporal")
    if t:
        lines.append(f"temporal: k {t['k']}, odometry {t['odom_topic'] or 'none'} ({t['odometry']} messages), "
                     "scans by mode: " + ", ".join(f"{m} {n}" for m, n in sorted(t["modes"].items())))
    blind = summary["rejected"].get("blind", 0)
    if blind:
        lines.append(f"blind: {blind} clouds without a usable point, published as all-unknown grids")
    if summary.get("shadow_share") is not None:
        lines.append(f"shadow: {summary['shadow_share']:.1%} of the visible cells published unknown behind obstacles "
                     "(obstacle.occlusion)")
    sat = summary.get("saturated") or {}
    if sat.get("clouds"):
        lines.append(f"saturated: {sat['clouds']} clouds held {sat['detection_limit']} points, the radar's detection "
                     "limit: far, weak obstacles can be missing from them (detection_limit)")
    lines.append("stage       p50_ms   p99_ms")
    for k, v in summary["stages"].items():
        lines.append(f"{k:<10} {v['p50_ms']:8.2f} {v['p99_ms']:8.2f}")
    return "\n".join(lines)


# ---- live playback over DDS ---------------------------------------------------------------------
def play_live(bag: Path, topic: str, rate: float = 1.0, record_out: Path | None = None, record_wait: float = 3.0,
              node_name: str = "rolls_replay", wait_for_subscriber: float = 10.0, domain_id: int | None = None
              ) -> dict:
    """Publish the bag's radar clouds on ``topic`` at the recorded rate (x ``rate``), sensor-data
    QoS, as raw CDR (stamps and bytes exactly as recorded). With ``record_out`` the node's
    output topics are recorded meanwhile (and ``record_wait`` s after the last cloud).
    ``domain_id``: the ROS domain (default: ``ROS_DOMAIN_ID``). Returns ``published``,
    ``wall_s``, ``recorded`` (messages written)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    node = rclpy.create_node(node_name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    recorder = None
    try:
        if record_out is not None:
            recorder = LiveRecorder(node, record_out)
        pub = node.create_publisher(PointCloud2, topic, qos_profile_sensor_data)
        deadline = time.monotonic() + wait_for_subscriber
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        if pub.get_subscription_count() == 0:
            raise RollsError(f"no subscriber on {topic} after {wait_for_subscriber:g} s (is occupancy_node running?)")
        if recorder is not None:
            recorder.wait_for_publishers(timeout=wait_for_subscriber, executor=executor)
        t_wall0, t_bag0, published = time.monotonic(), None, 0
        for timestamp, raw, _ in radar_messages(bag, topic):
            t_bag0 = timestamp if t_bag0 is None else t_bag0
            due = t_wall0 + (timestamp - t_bag0) / 1e9 / rate
            while (left := due - time.monotonic()) > 0:
                executor.spin_once(timeout_sec=min(left, 0.02))
            pub.publish(raw)
            published += 1
        wall = time.monotonic() - t_wall0
        end = time.monotonic() + (record_wait if recorder is not None else 0.2)
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        recorded = recorder.commit() if recorder is not None else 0
        recorder = None
        return {"published": published, "wall_s": wall, "recorded": recorded}
    finally:
        if recorder is not None:
            recorder.abort()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def _rclpy_type(msgtype: str) -> type:
    """The rclpy class of ``pkg/msg/Name`` (rosidl_runtime_py is not among the wheels)."""
    import importlib

    pkg, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


class LiveRecorder:
    """Records the node's output topics (raw CDR, no re-serialisation) into a new rosbag2,
    each message at its header stamp (the input cloud's stamp, as offline replay writes it)."""

    def __init__(self, node: Any, out: Path, topics: dict[str, str] | None = None):
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from rosbags.typesys import Stores, get_typestore

        self.topics = dict(topics or OUTPUT_TYPES)
        self.recorder = BagRecorder(out, get_typestore(Stores.ROS2_JAZZY))
        self.node = node
        self.counts = {t: 0 for t in self.topics}
        for topic, msgtype in self.topics.items():
            qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL if topic == OCCUPANCY_TOPIC
                             else DurabilityPolicy.VOLATILE)
            node.create_subscription(_rclpy_type(msgtype), topic, self._callback(topic, msgtype), qos, raw=True)

    def _callback(self, topic: str, msgtype: str):
        def cb(raw: bytes) -> None:
            # Bag time = header stamp (the input's; /diagnostics carries the node's clock). Every
            # output type starts with a std_msgs/Header, so the stamp is the first 8 bytes after the
            # 4-byte CDR encapsulation (byte 1: 1 = little endian).
            sec, nanosec = struct.unpack_from("<iI" if raw[1] == 1 else ">iI", raw, 4)
            self.recorder.write_raw(topic, msgtype, sec * 1_000_000_000 + nanosec, raw)
            self.counts[topic] += 1
        return cb

    def wait_for_publishers(self, timeout: float, executor: Any) -> None:
        deadline = time.monotonic() + timeout
        while self.node.count_publishers(OCCUPANCY_TOPIC) == 0 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)

    def commit(self) -> int:
        self.recorder.commit()
        return self.recorder.count

    def abort(self) -> None:
        self.recorder.abort()
