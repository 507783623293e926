"""The message classes of one flavour: rclpy (sensor_msgs.msg ...) or a rosbags typestore.

The adapters never import rclpy or rosbags at module load (msg_adapters depends on numpy
only); these helpers import them on call. Every builder in msg_adapters takes
``classes=`` with one of these, so the same call works for the live node (rclpy, published
over DDS) and for bag writing (rosbags, serialized to CDR)::

    from msg_adapters import rclpy_classes, rosbags_classes, numpy_to_occupancy_grid
    live = rclpy_classes()                      # sensor_msgs.msg.PointCloud2, ...
    bag = rosbags_classes()                     # Stores.ROS2_JAZZY typestore classes
    msg = numpy_to_occupancy_grid(grid, spec, live.header("lidar", (12, 5)), classes=live)
    raw = bag.typestore.serialize_cdr(numpy_to_occupancy_grid(grid, spec, bag.header("lidar", (12, 5)),
                                                               classes=bag), bag.OccupancyGrid.__msgtype__)

Decoders (read_points, occupancy_grid_to_numpy, image_to_numpy) need no classes: they
duck-type on field names. :class:`DiagnosticClasses` (:func:`rclpy_diagnostic_classes`,
:func:`rosbags_diagnostic_classes`) are the diagnostic_msgs classes of one flavour, for
/diagnostics.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .errors import AdapterError


@dataclass(frozen=True)
class MessageClasses:
    """One flavour's message classes, plus what its ``uint8[]`` / ``int8[]`` fields take.

    ``data_as``: ``"array"`` (rclpy: ``array.array``) or ``"ndarray"`` (rosbags: numpy).
    ``typestore`` is the rosbags typestore (for ``serialize_cdr``), None for rclpy.
    """

    PointCloud2: Any
    PointField: Any
    Header: Any
    Time: Any
    OccupancyGrid: Any
    MapMetaData: Any
    Pose: Any
    Point: Any
    Quaternion: Any
    Image: Any
    data_as: str
    typestore: Any = None

    def time(self, stamp: Any) -> Any:
        """builtin_interfaces/Time from ``(sec, nanosec)``, integer nanoseconds, or any object
        with ``sec`` and ``nanosec`` (e.g. the input cloud's ``header.stamp``)."""
        try:
            if isinstance(stamp, int):
                sec, nanosec = divmod(stamp, 1_000_000_000)
            elif hasattr(stamp, "sec") and hasattr(stamp, "nanosec"):
                sec, nanosec = int(stamp.sec), int(stamp.nanosec)
            else:
                sec, nanosec = (int(v) for v in stamp)
        except (TypeError, ValueError) as exc:
            raise AdapterError(f"stamp must be (sec, nanosec), int nanoseconds or a Time, got {stamp!r}") from exc
        if not (0 <= nanosec < 1_000_000_000 and -2**31 <= sec < 2**31):
            raise AdapterError(f"stamp out of range: sec={sec}, nanosec={nanosec}")
        return self.Time(sec=sec, nanosec=nanosec)

    def header(self, frame_id: str, stamp: Any = (0, 0)) -> Any:
        """std_msgs/Header with ``frame_id`` and ``stamp`` (see :meth:`time`)."""
        return self.Header(stamp=self.time(stamp), frame_id=str(frame_id))


def rclpy_classes() -> MessageClasses:
    """The rclpy message classes (needs the ROS 2 Jazzy sensor_msgs/nav_msgs/geometry_msgs wheels)."""
    try:
        from builtin_interfaces.msg import Time
        from geometry_msgs.msg import Point, Pose, Quaternion
        from nav_msgs.msg import MapMetaData, OccupancyGrid
        from sensor_msgs.msg import Image, PointCloud2, PointField
        from std_msgs.msg import Header
    except ImportError as exc:
        raise AdapterError(f"rclpy message packages are not installed ({exc})") from exc
    return MessageClasses(PointCloud2, PointField, Header, Time, OccupancyGrid, MapMetaData, Pose, Point,
                          Quaternion, Image, data_as="array")


def rosbags_classes(typestore: Any = None) -> MessageClasses:
    """The classes of a rosbags typestore (default: ``get_typestore(Stores.ROS2_JAZZY)``)."""
    if typestore is None:
        try:
            from rosbags.typesys import Stores, get_typestore
        except ImportError as exc:
            raise AdapterError(f"rosbags is not installed ({exc})") from exc
        typestore = get_typestore(Stores.ROS2_JAZZY)
    t = typestore.types
    try:
        return MessageClasses(
            t["sensor_msgs/msg/PointCloud2"], t["sensor_msgs/msg/PointField"], t["std_msgs/msg/Header"],
            t["builtin_interfaces/msg/Time"], t["nav_msgs/msg/OccupancyGrid"], t["nav_msgs/msg/MapMetaData"],
            t["geometry_msgs/msg/Pose"], t["geometry_msgs/msg/Point"], t["geometry_msgs/msg/Quaternion"],
            t["sensor_msgs/msg/Image"], data_as="ndarray", typestore=typestore)
    except KeyError as exc:
        raise AdapterError(f"the typestore lacks message type {exc}") from exc


@dataclass(frozen=True)
class DiagnosticClasses:
    """diagnostic_msgs classes of one flavour (rclpy or rosbags), beside :class:`MessageClasses`;
    ``level_as_bytes`` for rclpy, whose ``byte`` fields take ``bytes``."""

    DiagnosticArray: Any
    DiagnosticStatus: Any
    KeyValue: Any
    level_as_bytes: bool

    def array(self, stamp: Any, level: int, name: str, message: str, hardware_id: str, values: dict,
              classes: MessageClasses) -> Any:
        """``diagnostic_msgs/DiagnosticArray`` with one status: ``level`` (0 OK, 1 WARN, 2 ERROR),
        ``values`` as KeyValues (floats with 3 decimals), header stamp ``stamp`` built with
        ``classes`` of the same flavour (empty frame)."""
        kvs = [self.KeyValue(key=str(k), value=_fmt(v)) for k, v in values.items()]
        lvl = bytes([level]) if self.level_as_bytes else int(level)
        status = self.DiagnosticStatus(level=lvl, name=name, message=message, hardware_id=hardware_id, values=kvs)
        return self.DiagnosticArray(header=classes.header("", stamp), status=[status])


def _fmt(v: Any) -> str:
    return f"{v:.3f}" if isinstance(v, float) else str(v)


def rclpy_diagnostic_classes() -> DiagnosticClasses:
    """The rclpy diagnostic_msgs classes (needs the ROS 2 Jazzy diagnostic_msgs wheel)."""
    try:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    except ImportError as exc:
        raise AdapterError(f"rclpy message packages are not installed ({exc})") from exc
    return DiagnosticClasses(DiagnosticArray, DiagnosticStatus, KeyValue, level_as_bytes=True)


def rosbags_diagnostic_classes(typestore: Any) -> DiagnosticClasses:
    """The diagnostic_msgs classes of a rosbags typestore (e.g. ``rosbags_classes().typestore``)."""
    t = typestore.types
    try:
        return DiagnosticClasses(t["diagnostic_msgs/msg/DiagnosticArray"], t["diagnostic_msgs/msg/DiagnosticStatus"],
                                 t["diagnostic_msgs/msg/KeyValue"], level_as_bytes=False)
    except KeyError as exc:
        raise AdapterError(f"the typestore lacks message type {exc}") from exc
