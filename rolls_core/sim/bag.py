"""rosbag2 writing through ``rosbags`` (ROS 2 Jazzy typestore), messages of DESIGN.md section 4."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from msg_adapters import numpy_to_pointcloud2

from ..atomic import replace_dir
from ..errors import RollsError
from ..geometry import quaternion_from_matrix
from .ego import EgoState, Rigid

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
TFMESSAGE = "tf2_msgs/msg/TFMessage"

# topic -> message type: the simulator's defaults (DESIGN.md section 4)
TOPICS = {
    "/radar/points": POINTCLOUD2,
    "/lidar/points": POINTCLOUD2,
    "/lidar/points_clean": POINTCLOUD2,
    "/eval/occupancy_gt": POINTCLOUD2,
    "/eval/radar_motion": POINTCLOUD2,
    "/tf_static": TFMESSAGE,
    "/odom": ODOMETRY,
}


def _latched_qos():
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    inf = QosTime(2147483647, 4294967295)
    return [Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL, inf, inf,
                QosLiveliness.AUTOMATIC, inf, False)]


class BagWriter:
    """Writes the simulator topics to a rosbag2 at a temporary path; :meth:`commit` renames it
    to ``out`` (replacing an older rosbag2 there), :meth:`abort` removes it."""

    def __init__(self, out: Path, storage: str = "mcap"):
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        if storage not in ("mcap", "sqlite3"):
            raise RollsError(f"storage must be 'mcap' or 'sqlite3', got {storage!r}")
        self.out = Path(out)
        if self.out.exists() and not (self.out.is_dir() and (self.out / "metadata.yaml").exists()):
            raise RollsError(f"{self.out}: exists and is not a rosbag2 directory; refusing to replace it")
        if not self.out.parent.exists():
            raise RollsError(f"{self.out}: parent directory {self.out.parent} does not exist")
        # a hidden staging folder holding a bag of the final name, so storage files are named right
        self.staging = self.out.with_name(f".{self.out.name}.partial")
        if self.staging.exists():
            shutil.rmtree(self.staging)
        self.staging.mkdir()
        self.tmp = self.staging / self.out.name
        self.ts = get_typestore(Stores.ROS2_JAZZY)
        self.t = self.ts.types
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self.writer = Writer(self.tmp, version=9, storage_plugin=plugin)
        self.writer.open()
        self.conns = {}
        for topic, msgtype in TOPICS.items():
            qos = _latched_qos() if topic == "/tf_static" else ()
            self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=self.ts, offered_qos_profiles=qos)
        self.counts = dict.fromkeys(TOPICS, 0)

    # ---- messages -----------------------------------------------------------------------
    def header(self, stamp_ns: int, frame: str):
        t = self.t
        return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 10**9),
                                                                              nanosec=int(stamp_ns % 10**9)),
                                        frame_id=frame)

    def cloud(self, points: np.ndarray, stamp_ns: int, frame: str):
        return numpy_to_pointcloud2(points, self.header(stamp_ns, frame), self.t[POINTCLOUD2],
                                    self.t["sensor_msgs/msg/PointField"], data_as="ndarray")

    def _vec(self, v):
        return self.t["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def _quat(self, rot):
        x, y, z, w = quaternion_from_matrix(rot)
        return self.t["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)

    def tf_static(self, transforms: dict[tuple[str, str], Rigid], stamp_ns: int):
        """One TFMessage of ``{(parent, child): pose of child in parent}``."""
        t = self.t
        items = [t["geometry_msgs/msg/TransformStamped"](
            header=self.header(stamp_ns, parent), child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](translation=self._vec(tf.trans), rotation=self._quat(tf.rot)))
            for (parent, child), tf in transforms.items()]
        return t[TFMESSAGE](transforms=items)

    def odometry(self, state: EgoState, stamp_ns: int):
        """Pose of base_link in ``odom``; twist in base_link (REP 105 / nav_msgs convention)."""
        t = self.t
        rot, p = state.pose.rot, state.pose.trans
        cov = np.zeros(36)
        cov[[0, 7, 14, 21, 28, 35]] = [1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6]
        pose = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]),
                                                                                 z=float(p[2])),
                                           orientation=self._quat(rot))
        twist = t["geometry_msgs/msg/Twist"](linear=self._vec(rot.T @ state.velocity),
                                             angular=self._vec(rot.T @ state.omega))
        return t[ODOMETRY](header=self.header(stamp_ns, "odom"), child_frame_id="base_link",
                           pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
                           twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov.copy()))

    # ---- writing ------------------------------------------------------------------------
    def set_radar_sensor(self, preset: str) -> None:
        """Name the simulated radar in the bag's metadata (``custom_data``): ``rolls.radar_preset``
        (the simulator's preset), ``rolls.sensor`` (the input-side preset that decodes
        ``/radar/points``: ``data.sensor`` / ``--sensor``)."""
        from .presets import radar_preset

        self.writer.set_custom_data("rolls.radar_preset", preset)
        self.writer.set_custom_data("rolls.sensor", radar_preset(preset).sensor)

    def write(self, topic: str, msg, stamp_ns: int) -> None:
        data = self.ts.serialize_cdr(msg, TOPICS[topic])
        self.writer.write(self.conns[topic], int(stamp_ns), data)
        self.counts[topic] += 1

    def commit(self) -> Path:
        self.writer.close()
        replace_dir(self.tmp, self.out)
        self.staging.rmdir()
        return self.out

    def abort(self) -> None:
        try:
            self.writer.close()
        except Exception:  # the writer may be half-open; the directory goes either way
            pass
        shutil.rmtree(self.staging, ignore_errors=True)
