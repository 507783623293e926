"""Reading paired radar / LiDAR scans from rosbag2 (mcap, sqlite3) and ROS 1 ``.bag`` files.

Two passes over a bag through ``rosbags.highlevel.AnyReader``:

1. header stamps and frame ids of every cloud, read straight from the serialized bytes (no
   cloud is decoded), plus ``/tf_static``; then pairing (:func:`.pairing.pair_by_stamp`), the
   radar -> LiDAR extrinsic (:func:`.extrinsics.resolve_extrinsic`) and the LiDAR's pose in the
   grid frame (:func:`_lidar_in_grid`: ``data.base_to_lidar``, ``/tf_static``, or a ground-plane
   fit of the first paired LiDAR scans, :mod:`.ground`);
2. the clouds a pair needs, decoded with ``msg_adapters.pointcloud2_to_features`` and joined
   as they stream by, so memory holds only the scans waiting for their partner. The LiDAR's
   per-point ``data.lidar_label_field`` (when the cloud has it) is read in its own integer type
   and mapped through ``data.label_table`` to rolls classes (:attr:`PairedScan.lidar_labels`).

Frames: radar, LiDAR and ground truth are yielded in ``cfg.grid.frame_id``. A ground-aligned
grid (``base_footprint``) is reached through ``T_grid_lidar`` (the radar through
``T_grid_lidar @ T_lidar_radar``); a legacy (``ground_aligned: false``) grid is the LiDAR frame
itself, whatever the LiDAR's frame name, and the LiDAR points pass untouched.

Ground truth: the bag's ``data.gt_topic`` when present and usable, else the LiDAR labels
(:func:`rolls_core.labels.frame.frame_ground_truth`); the bag report's ``gt_source`` says which gave it.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from msg_adapters import AdapterError, pointcloud2_to_features

from ..errors import RollsError
from ..labels.semantic import map_point_labels
from .config import LabelsConfig
from ..geometry import StaticTransforms, from_xyz_rpy, invert, transform_points
from ..motion import OdometryBuffer, odometry_to_pose
from .extrinsics import resolve_extrinsic
from .ground import fit_ground
from .pairing import pair_by_stamp

TF_STATIC = "/tf_static"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
# LiDAR clouds: column 3 is the return intensity; no Doppler.
LIDAR_ALIASES = {"power": ("intensity", "Intensity", "reflectivity", "i"), "doppler": ()}
GROUND_FIT_SCANS = 3  # paired LiDAR scans (the first ones) that the ground-plane fit uses


@dataclass
class PairedScan:
    """One radar scan with its LiDAR partner, both in the grid frame (``cfg.grid.frame_id``).

    Attributes:
        index: the radar scan's index in the bag's radar topic.
        radar: ``[P, 5]`` float32 x y z power doppler, grid frame.
        lidar: ``[N, 5]`` float32 x y z intensity 0, grid frame.
        radar_ns, lidar_ns: header stamps (ns).
        gt: ``[M, 4]`` float32 simulator ground-truth voxel centres x y z label (grid frame), or None.
        lidar_labels: ``[N]`` uint8 rolls classes of ``lidar``'s rows (``data.lidar_label_field``
            mapped through ``data.label_table``), or None when the cloud has no such field.
        lidar_origin: ``[3]`` float64 LiDAR position in the grid frame (m; zeros for a legacy grid).
        odom_pose: ``[4, 4]`` float64 ``T_odom_grid``, the grid frame's pose in the odometry frame at
            ``radar_ns`` (``data.odom_topic`` interpolated, :func:`odometry_in_grid`); NaN without one.
        odom_twist: ``[6]`` float64 the grid frame's linear (m/s) and angular (rad/s) velocity in
            its own axes at ``radar_ns``; NaN without one.
    """

    index: int
    radar: np.ndarray
    lidar: np.ndarray
    radar_ns: int
    lidar_ns: int
    gt: np.ndarray | None = None
    lidar_labels: np.ndarray | None = None
    lidar_origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    odom_pose: np.ndarray = field(default_factory=lambda: np.full((4, 4), np.nan))
    odom_twist: np.ndarray = field(default_factory=lambda: np.full(6, np.nan))


def _open(bag: Path):
    """An unopened reader of ``bag`` that recovers a damaged rosbag2 (:class:`.recovery.BagReader`)."""
    from .recovery import BagReader

    return BagReader(bag)


def static_transforms(bag: str | Path) -> StaticTransforms:
    """The bag's ``/tf_static`` tree (every TFMessage of the topic; empty when it has none)."""
    tf = StaticTransforms()
    with _open(Path(bag)) as reader:
        conns = [c for c in reader.connections if c.topic == TF_STATIC]
        for conn, _, raw in reader.messages(connections=conns) if conns else ():  # [] would read every topic
            tf.add_tf_message(reader.deserialize(raw, conn.msgtype))
    return tf


class BadCloud(RollsError):
    """A cloud of a bag that cannot be read; the others still can. ``reason`` omits the topic."""

    def __init__(self, topic: str, reason: str):
        super().__init__(f"{topic}: {reason}")
        self.reason = reason


def _header(raw: memoryview | bytes, ros2: bool) -> tuple[int, str]:
    """``(stamp ns, frame_id)`` of a serialized message that starts with a std_msgs/Header.

    ROS 2 CDR: 4-byte encapsulation (byte 1: 1 = little endian), int32 sec, uint32 nanosec,
    uint32 length + frame_id with NUL. ROS 1: uint32 seq, uint32 secs, uint32 nsecs, uint32
    length + frame_id. Reading these 16+ bytes avoids decoding multi-MB clouds for pairing.
    """
    if ros2:
        endian = "<" if raw[1] == 1 else ">"
        sec, nsec, n = struct.unpack_from(endian + "iII", raw, 4)
        frame = bytes(raw[16:16 + max(n - 1, 0)])
    else:
        sec, nsec, n = struct.unpack_from("<III", raw, 4)
        frame = bytes(raw[16:16 + n])
    return sec * 1_000_000_000 + nsec, frame.decode("utf-8", "replace")


def _features(reader, conn, raw, aliases=None) -> np.ndarray:
    return _cloud(reader, conn, raw, aliases).features


def _cloud(reader, conn, raw, aliases=None, extra=()):
    try:
        msg = reader.deserialize(raw, conn.msgtype)
    except Exception as exc:  # noqa: BLE001 - rosbags raises many types for bytes that are no message
        raise BadCloud(conn.topic, f"cannot deserialize ({type(exc).__name__}: {exc})") from exc
    try:
        return pointcloud2_to_features(msg, aliases, extra)
    except AdapterError as exc:
        raise BadCloud(conn.topic, str(exc)) from exc


def _lidar(reader, conn, raw, field: str | None, lut) -> tuple[np.ndarray, np.ndarray | None]:
    """A LiDAR cloud -> ``(features [N, 5], rolls classes [N] uint8 or None)``."""
    cloud = _cloud(reader, conn, raw, LIDAR_ALIASES, (field,) if field else ())
    raw_labels = cloud.extra.get(field) if field else None
    if raw_labels is None:
        return cloud.features, None
    try:
        return cloud.features, map_point_labels(raw_labels, lut, field)
    except RollsError as exc:
        raise BadCloud(conn.topic, str(exc)) from exc


def iter_paired_scans(bag: str | Path, cfg: LabelsConfig, report: dict | None = None,
                      on_skip: Callable[[dict], None] | None = None) -> Iterator[PairedScan]:
    """Yield the bag's radar scans that have a LiDAR partner, in the grid frame.

    ``report`` (a dict) is filled with topics, counts (``radar_scans``, ``lidar_scans``,
    ``paired``, ``unpaired_radar``, ``gt_frames``, ``lidar_label_scans``: decoded LiDAR scans
    with the label field), frames, the extrinsic used (``T_lidar_radar`` and the radar's pose in the
    grid frame ``T_grid_radar``), ``grid_frame`` (``frame``, ``source``:
    ``lidar`` for a legacy grid, ``config``, ``tf_static`` or ``ground_fit``, ``T_grid_lidar``),
    ``ground_fit`` (:meth:`.ground.GroundFit.to_dict`, when the fit gave the frame), ``recovery`` (None, or what a damaged
    bag gave: :class:`.recovery.BagReader`) and ``skipped_clouds``: one dict per cloud that
    could not be read (``topic``, ``index`` in its topic, ``stamp_ns`` or None, ``reason``),
    also handed to ``on_skip``; the scans that need a skipped cloud are not yielded. Raises
    :class:`RollsError` for a missing topic, a missing extrinsic or an unreadable bag.
    """
    from rosbags.highlevel import AnyReaderError

    bag = Path(bag)
    report = {} if report is None else report
    try:
        reader = _open(bag)
        reader.open()
    except (AnyReaderError, OSError, ValueError, KeyError, struct.error) as exc:
        raise RollsError(f"{bag}: cannot open bag, truncated or corrupt? ({type(exc).__name__}: {exc})") from exc
    report["recovery"] = reader.recovery
    report["skipped_clouds"] = []

    def skip(topic: str, index: int, stamp: int | None, reason: str) -> None:
        entry = {"topic": topic, "index": index, "stamp_ns": stamp, "reason": reason}
        report["skipped_clouds"].append(entry)
        if on_skip is not None:
            on_skip(entry)

    try:
        yield from _scans(reader, bag, cfg, report, skip)
    except (AnyReaderError, struct.error, EOFError) as exc:
        raise RollsError(f"{bag}: bag is truncated or corrupt ({type(exc).__name__}: {exc})") from exc
    finally:
        reader.close()


def _scans(reader, bag: Path, cfg: LabelsConfig, report: dict, skip: Callable) -> Iterator[PairedScan]:
    d = cfg.data
    ros2 = reader.is2
    by_topic: dict[str, list] = {}
    for c in reader.connections:
        by_topic.setdefault(c.topic, []).append(c)
    for role, topic in (("radar", d.radar_topic), ("LiDAR", d.lidar_topic)):
        if topic not in by_topic:
            raise RollsError(f"{bag}: no {role} topic {topic!r} (topics: {sorted(by_topic)}); "
                             f"set data.{role.lower()}_topic or data.preset")
    for topic in (d.radar_topic, d.lidar_topic):
        types = {c.msgtype for c in by_topic[topic]}
        if types != {POINTCLOUD2}:
            raise RollsError(f"{bag}: topic {topic!r} has type {', '.join(sorted(types))}, expected {POINTCLOUD2} "
                             "(e.g. record a Livox driver with PointCloud2 output)")
    gt_topic = d.gt_topic if d.gt_topic in by_topic else None
    sensor = d.radar_sensor(bag)
    report["sensor"] = sensor.name
    cloud_topics = {"radar": d.radar_topic, "lidar": d.lidar_topic}
    if gt_topic:
        cloud_topics["gt"] = gt_topic
    kind_of = {t: k for k, t in cloud_topics.items()}
    report["topics"] = dict(cloud_topics)

    # ---- pass 1: stamps, frame ids, tf_static ------------------------------------------
    stamps: dict[str, list[int]] = {k: [] for k in cloud_topics}
    # a cloud's index in its topic, per stamp: a cloud without a readable header has no stamp
    topic_index: dict[str, list[int]] = {k: [] for k in cloud_topics}
    seen = {k: 0 for k in cloud_topics}
    frames: dict[str, str] = {}
    tf = StaticTransforms()
    odom_conns = [c for c in by_topic.get(d.odom_topic, []) if c.msgtype == ODOMETRY] if d.odom_topic else []
    odom = OdometryBuffer(max_age_s=1e7)  # the whole bag (sorted, any order), interpolated at radar stamps
    odom_child = None
    conns = [c for t in list(cloud_topics.values()) + [TF_STATIC] for c in by_topic.get(t, [])] + odom_conns
    for conn, _, raw in reader.messages(connections=conns):
        if conn.topic == TF_STATIC:
            tf.add_tf_message(reader.deserialize(raw, conn.msgtype))
            continue
        if conn.topic == d.odom_topic:
            msg = reader.deserialize(raw, conn.msgtype)
            odom.add(*odometry_to_pose(msg))
            odom_child = odom_child or msg.child_frame_id
            continue
        kind = kind_of[conn.topic]
        i, seen[kind] = seen[kind], seen[kind] + 1
        try:
            ns, frame = _header(memoryview(raw), ros2)
        except (struct.error, IndexError) as exc:
            skip(conn.topic, i, None, f"no readable header ({exc})")
            continue
        stamps[kind].append(ns)
        topic_index[kind].append(i)
        if frame and kind not in frames:
            frames[kind] = frame
    radar_ns = np.asarray(stamps["radar"], np.int64)
    lidar_ns = np.asarray(stamps["lidar"], np.int64)
    pairing = pair_by_stamp(radar_ns, lidar_ns, d.pair_tolerance)
    radar_frame = frames.get("radar", d.radar_frame)
    lidar_frame = frames.get("lidar", d.lidar_frame)
    report.update(radar_scans=int(radar_ns.size), lidar_scans=int(lidar_ns.size),
                  paired=int(pairing.paired.sum()), unpaired_radar=pairing.unpaired,
                  radar_frame=radar_frame, lidar_frame=lidar_frame)
    if radar_ns.size == 0 or lidar_ns.size == 0:
        raise RollsError(f"{bag}: {radar_ns.size} radar and {lidar_ns.size} LiDAR scans; nothing to pair")
    t_lidar_radar, how = resolve_extrinsic(tf, radar_frame, lidar_frame, d.radar_to_lidar, d.extrinsic_source,
                                           where=str(bag))
    report["extrinsic"] = {"source": how, "from": radar_frame, "to": lidar_frame,
                           "T_lidar_radar": np.round(t_lidar_radar, 9).tolist()}
    t_grid_lidar = _lidar_in_grid(reader, by_topic[d.lidar_topic], tf, cfg, lidar_frame, pairing,
                                  topic_index["lidar"], bag, report)
    t_grid_radar = t_grid_lidar @ t_lidar_radar
    report["extrinsic"]["T_grid_radar"] = np.round(t_grid_radar, 9).tolist()
    odom_pose, odom_twist = odometry_in_grid(odom, odom_child, tf, cfg.grid.frame_id, lidar_frame, t_grid_lidar,
                                             radar_ns, report)
    moved = cfg.grid.ground_aligned  # a legacy grid is the LiDAR frame: its points pass untouched
    gt_of = np.full(radar_ns.size, -1, np.int64)
    t_lidar_gt = None  # GT frame -> grid frame (the name kept from the LiDAR-frame grid)
    if gt_topic:
        gt_frame = frames.get("gt", lidar_frame)
        if moved and gt_frame == cfg.grid.frame_id:
            t_lidar_gt = np.eye(4)
        else:
            t_lidar_gt = tf.lookup(lidar_frame, gt_frame)
            t_lidar_gt = None if t_lidar_gt is None else t_grid_lidar @ t_lidar_gt
        if t_lidar_gt is None:
            report["gt_skipped"] = f"no /tf_static from GT frame {gt_frame!r} to {lidar_frame!r}"
        else:
            # GT describes the world at the LiDAR scan's time: pair it with the radar scan's LiDAR partner
            partner_ns = lidar_ns[np.maximum(pairing.lidar_index, 0)]
            gt_of = pair_by_stamp(partner_ns, np.asarray(stamps["gt"], np.int64), d.pair_tolerance).lidar_index
            gt_of[~pairing.paired] = -1
    report["gt_frames"] = int(np.count_nonzero(gt_of[pairing.paired] >= 0)) if t_lidar_gt is not None else 0

    # ---- pass 2: decode what the pairs need and join them as they stream by ------------
    wanted = np.flatnonzero(pairing.paired)
    if wanted.size == 0:
        return
    need = {"radar": {int(r): [int(r)] for r in wanted}, "lidar": {}, "gt": {}}
    for r in wanted:
        need["lidar"].setdefault(int(pairing.lidar_index[r]), []).append(int(r))
        if gt_of[r] >= 0 and t_lidar_gt is not None:
            need["gt"].setdefault(int(gt_of[r]), []).append(int(r))
    missing = {int(r): 2 + int(gt_of[r] >= 0 and t_lidar_gt is not None) for r in wanted}
    label_field = d.lidar_label_field
    lut = d.label_lut() if label_field else None
    report["lidar_label_scans"] = 0
    uses = {k: {i: len(v) for i, v in need[k].items()} for k in need}
    store: dict[tuple[str, int], np.ndarray] = {}

    def keys_of(r: int) -> tuple:
        gi = int(gt_of[r]) if t_lidar_gt is not None else -1
        return (("radar", r), ("lidar", int(pairing.lidar_index[r]))) + ((("gt", gi),) if gi >= 0 else ())

    def release(key: tuple) -> None:  # one scan fewer needs this cloud
        uses[key[0]][key[1]] -= 1
        if uses[key[0]][key[1]] == 0:
            store.pop(key, None)
            need[key[0]].pop(key[1], None)  # not decoded at all when nothing needs it any more

    dead: set[int] = set()  # radar scans that need a bad cloud
    position = {k: {n: p for p, n in enumerate(topic_index[k])} for k in cloud_topics}
    counter = {k: -1 for k in cloud_topics}
    conns = [c for t in cloud_topics.values() for c in by_topic[t]]
    for conn, _, raw in reader.messages(connections=conns):
        kind = kind_of[conn.topic]
        counter[kind] += 1
        i = position[kind].get(counter[kind], -1)  # its place among the clouds with a stamp
        if i not in need[kind]:
            continue
        try:
            if kind == "radar":  # power and Doppler onto the model's scale by the data.sensor preset
                radar = _features(reader, conn, raw, sensor.aliases())
                store[kind, i] = transform_points(sensor.to_model(radar), t_grid_radar)
            elif kind == "lidar":
                lidar, labels = _lidar(reader, conn, raw, label_field, lut)
                store[kind, i] = (transform_points(lidar, t_grid_lidar) if moved else lidar), labels
                report["lidar_label_scans"] += store[kind, i][1] is not None
            else:
                gt = _features(reader, conn, raw, {"power": ("label",), "doppler": ()})[:, :4]
                store[kind, i] = transform_points(gt, t_lidar_gt)
        except BadCloud as exc:
            skip(conn.topic, counter[kind], int(stamps[kind][i]), exc.reason)
            for r in need[kind].pop(i):
                if r not in dead:
                    dead.add(r)
                    for key in keys_of(r):
                        if key != (kind, i):
                            release(key)
            continue
        for r in need[kind][i]:
            if r in dead:
                continue
            missing[r] -= 1
            if missing[r]:
                continue
            li, gi = int(pairing.lidar_index[r]), int(gt_of[r]) if t_lidar_gt is not None else -1
            lidar, labels = store["lidar", li]
            yield PairedScan(topic_index["radar"][r], store["radar", r], lidar, int(radar_ns[r]), int(lidar_ns[li]),
                             store.get(("gt", gi)) if gi >= 0 else None, labels, t_grid_lidar[:3, 3].copy(),
                             odom_pose[r], odom_twist[r])
            for key in keys_of(r):
                release(key)


def odometry_in_grid(odom: OdometryBuffer, child: str | None, tf: StaticTransforms, grid_frame: str,
                     lidar_frame: str, t_grid_lidar: np.ndarray, radar_ns: np.ndarray, report: dict
                     ) -> tuple[np.ndarray, np.ndarray]:
    """``(T_odom_grid [N, 4, 4], twist [N, 6])`` float64 at the ``radar_ns [N]`` stamps, NaN where
    odometry does not cover a stamp (:meth:`rolls_core.motion.OdometryBuffer.pose_at`'s rules).

    Odometry gives ``T_odom_child`` (``child`` its ``child_frame_id``); the grid frame sits at
    ``T_child_grid``: the identity when ``child`` is the grid frame, else ``T_child_lidar
    T_grid_lidar^-1`` through ``/tf_static``. The twist is moved from ``child`` to the grid
    frame's origin and axes. ``report["odometry"]``: frames covered and the frame used, or why none."""
    n = radar_ns.size
    pose, twist = np.full((n, 4, 4), np.nan), np.full((n, 6), np.nan)
    if not len(odom):
        report["odometry"] = {"frames": 0, "reason": "no odometry messages"}
        return pose, twist
    t_child_lidar = np.eye(4) if child.lstrip("/") == lidar_frame.lstrip("/") else tf.lookup(child, lidar_frame)
    if child.lstrip("/") == grid_frame.lstrip("/"):
        t_child_grid = np.eye(4)
    elif t_child_lidar is not None:
        t_child_grid = t_child_lidar @ invert(t_grid_lidar)
    else:
        report["odometry"] = {"frames": 0, "reason": f"no /tf_static from odometry frame {child!r} to {lidar_frame!r}"}
        return pose, twist
    rot, lever = t_child_grid[:3, :3], t_child_grid[:3, 3]
    for r, stamp in enumerate(radar_ns.tolist()):  # one interpolation per scan
        p, _ = odom.pose_at(stamp)
        if p is None:
            continue
        pose[r] = p @ t_child_grid
        tw = odom.twist_at(stamp)
        if tw is not None:
            twist[r] = np.concatenate([rot.T @ (tw[:3] + np.cross(tw[3:], lever)), rot.T @ tw[3:]])
    report["odometry"] = {"frames": int(np.isfinite(pose[:, 0, 0]).sum()), "child_frame": child,
                          "T_child_grid": np.round(t_child_grid, 9).tolist()}
    return pose, twist


def _lidar_in_grid(reader, conns: list, tf: StaticTransforms, cfg: LabelsConfig, lidar_frame: str, pairing,
                   lidar_index: list[int], bag: Path, report: dict) -> np.ndarray:
    """``T_grid_lidar`` (4x4) of a bag, recorded in ``report["grid_frame"]`` (and ``["ground_fit"]``).

    Legacy grid: the identity. Ground-aligned grid: ``data.base_to_lidar`` when set, else the
    ``/tf_static`` chain grid frame -> LiDAR, else a ground-plane fit (:func:`.ground.fit_ground`) of
    the first :data:`GROUND_FIT_SCANS` LiDAR scans that partner a radar scan (an unreadable one is
    passed over here; the second pass reports it)."""
    grid_frame = cfg.grid.frame_id
    if not cfg.grid.ground_aligned:
        t, source = np.eye(4), "lidar"
    elif cfg.data.base_to_lidar is not None:
        t, source = from_xyz_rpy(cfg.data.base_to_lidar), "config"
    elif (t := tf.lookup(grid_frame, lidar_frame)) is not None:
        source = "tf_static"
    else:
        partners = np.unique(pairing.lidar_index[pairing.paired])
        wanted = {lidar_index[int(i)] for i in partners[:GROUND_FIT_SCANS]}  # positions in the topic
        scans = []
        for n, (conn, _, raw) in enumerate(reader.messages(connections=conns)):
            if n in wanted:
                try:
                    scans.append(_features(reader, conn, raw, LIDAR_ALIASES))
                except BadCloud:
                    pass
                if len(scans) == len(wanted) or n >= max(wanted):
                    break
        where = f"{bag}: no /tf_static from grid frame {grid_frame!r} to LiDAR frame {lidar_frame!r}; ground fit"
        fit = fit_ground(np.concatenate(scans) if scans else np.zeros((0, 3)), len(scans), where=where)
        t, source = fit.T_base_lidar, "ground_fit"
        report["ground_fit"] = fit.to_dict()
    report["grid_frame"] = {"frame": grid_frame, "source": source, "T_grid_lidar": np.round(t, 9).tolist()}
    return t


def format_skipped(entry: dict) -> str:
    """One line naming a skipped cloud (an entry of ``skipped_clouds``): topic, index in the topic,
    header stamp (s) and reason."""
    stamp = "no stamp" if entry["stamp_ns"] is None else f"stamp {entry['stamp_ns'] / 1e9:.6f}"
    return f"skipped {entry['topic']} #{entry['index']} ({stamp}): {entry['reason']}"


def topic_messages(bag: str | Path, topic: str) -> list[tuple[int, object]]:
    """``(header stamp ns, message)`` of every message on ``topic`` of a rosbag2 / ROS 1 bag, in
    bag order (messages deserialized by rosbags; for figures and tests, not the labelling path)."""
    with _open(Path(bag)) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:  # rosbags reads every topic for an empty connection list
            return []
        out = []
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            out.append((msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec, msg))
        return out
