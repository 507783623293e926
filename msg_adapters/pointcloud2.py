"""sensor_msgs/PointCloud2 <-> numpy, for rclpy and rosbags message objects alike.

Duck typing: a message is anything with ``height, width, fields, is_bigendian, point_step,
row_step, data`` (and ``header``), each field anything with ``name, offset, datatype, count``.
Decoding builds one numpy dtype from the PointFields and takes a zero-copy ``np.frombuffer``
view of ``data`` (in the style of sensor_msgs_py.point_cloud2); no per-point Python.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from .errors import AdapterError

# sensor_msgs/PointField datatype constants -> numpy base type
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
DATATYPES: dict[int, np.dtype] = {
    INT8: np.dtype("i1"), UINT8: np.dtype("u1"), INT16: np.dtype("i2"), UINT16: np.dtype("u2"),
    INT32: np.dtype("i4"), UINT32: np.dtype("u4"), FLOAT32: np.dtype("f4"), FLOAT64: np.dtype("f8"),
}
_NP_TO_DATATYPE = {v.str[1:]: k for k, v in DATATYPES.items()}

# DESIGN.md section 3: vendor names of the optional features, in lookup order.
FEATURE_NAMES = ("x", "y", "z", "power", "doppler")
DEFAULT_ALIASES: dict[str, tuple[str, ...]] = {
    "power": ("power", "Power", "rcs", "RCS", "intensity", "snr", "snr_db"),
    "doppler": ("doppler", "Doppler", "velocity", "v", "v_r", "v_doppler_mps"),
}


def _msg_name(msg: Any) -> str:
    hdr = getattr(msg, "header", None)
    frame = getattr(hdr, "frame_id", "") if hdr is not None else ""
    return f"PointCloud2(frame_id={frame!r})"


def _as_buffer(data: Any) -> memoryview | bytes:
    """The message's data without copying where possible (rclpy gives array.array, rosbags ndarray)."""
    if isinstance(data, np.ndarray):
        return data.view(np.uint8).reshape(-1) if data.dtype != np.uint8 else data.reshape(-1)
    if isinstance(data, (bytes, bytearray, memoryview)):
        return data
    try:
        return memoryview(data).cast("B")
    except TypeError:
        return bytes(data)  # e.g. a list of ints: one unavoidable copy


def pointcloud2_dtype(fields: Iterable[Any], point_step: int, bigendian: bool = False,
                      where: str = "PointCloud2") -> np.dtype:
    """The structured dtype of one point: each PointField at its offset, itemsize ``point_step``.

    A field with ``count > 1`` becomes a sub-array of that length.
    """
    names, formats, offsets = [], [], []
    order = ">" if bigendian else "<"
    for f in fields:
        name, dt, off, cnt = str(f.name), int(f.datatype), int(f.offset), int(f.count)
        if dt not in DATATYPES:
            raise AdapterError(f"{where}: field {name!r} has unknown datatype {dt}")
        if name in names:
            raise AdapterError(f"{where}: duplicate field name {name!r}")
        if not name:
            raise AdapterError(f"{where}: a field has an empty name")
        if off < 0 or cnt < 0:
            raise AdapterError(f"{where}: field {name!r} has a negative offset or count")
        if cnt == 0:
            continue  # a zero-count field occupies nothing
        base = DATATYPES[dt].newbyteorder(order)
        size = base.itemsize * cnt
        if off + size > point_step:
            raise AdapterError(
                f"{where}: field {name!r} (offset {off}, {size} bytes) does not fit point_step {point_step}")
        names.append(name)
        formats.append(base if cnt == 1 else np.dtype((base, (cnt,))))
        offsets.append(off)
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    except (ValueError, TypeError) as exc:  # e.g. overlapping fields numpy refuses
        raise AdapterError(f"{where}: fields cannot form a point layout ({exc})") from exc


def read_points(msg: Any) -> np.ndarray:
    """PointCloud2 -> structured array ``[height * width]`` (a view into ``msg.data`` when the
    rows are contiguous; otherwise rows are gathered once). Raises :class:`AdapterError`."""
    where = _msg_name(msg)
    try:
        height, width = int(msg.height), int(msg.width)
        point_step, row_step = int(msg.point_step), int(msg.row_step)
        fields = list(msg.fields)
        bigendian = bool(msg.is_bigendian)
        data = msg.data
    except (AttributeError, TypeError, ValueError) as exc:
        raise AdapterError(f"{where}: not a PointCloud2 ({exc})") from exc
    if height < 0 or width < 0 or point_step < 0 or row_step < 0:
        raise AdapterError(f"{where}: negative height/width/point_step/row_step")
    n = height * width
    if n and point_step <= 0:
        raise AdapterError(f"{where}: point_step is 0 for a non-empty cloud")
    dtype = pointcloud2_dtype(fields, max(point_step, 1), bigendian, where) if point_step > 0 else \
        pointcloud2_dtype([], 1, bigendian, where)
    if n == 0:
        return np.zeros(0, dtype=dtype)
    if row_step < width * point_step:
        raise AdapterError(f"{where}: row_step {row_step} < width {width} * point_step {point_step}")
    buf = _as_buffer(data)
    nbytes = len(buf) if not isinstance(buf, np.ndarray) else buf.nbytes
    needed = (height - 1) * row_step + width * point_step
    if nbytes < needed:
        raise AdapterError(f"{where}: data has {nbytes} bytes, height*row_step needs {height * row_step}")
    if row_step == width * point_step:
        return np.frombuffer(buf, dtype=dtype, count=n)
    # Padding between rows: view each row, then gather rows (one copy, vectorized).
    raw = np.frombuffer(buf, dtype=np.uint8, count=needed)
    rows = np.lib.stride_tricks.as_strided(raw, shape=(height, width * point_step), strides=(row_step, 1))
    return np.ascontiguousarray(rows).view(dtype).reshape(n)


@dataclass
class CloudFeatures:
    """Result of :func:`pointcloud2_to_features`.

    Attributes:
        features: ``[N, 5]`` float32 x, y, z, power, doppler (sensor frame, metres, m/s).
        dropped_nonfinite: rows removed because a used value was NaN or Inf.
        missing: optional features absent from the cloud (filled with 0).
        source_fields: feature name -> field name used.
    """

    features: np.ndarray
    dropped_nonfinite: int = 0
    missing: tuple[str, ...] = ()
    source_fields: dict[str, str] = field(default_factory=dict)


def _first_column(points: np.ndarray, name: str) -> np.ndarray:
    col = points[name]
    return col[:, 0] if col.ndim > 1 else col


def pointcloud2_to_features(msg: Any, aliases: dict[str, Sequence[str]] | None = None) -> CloudFeatures:
    """PointCloud2 -> ``[N, 5]`` float32 (x, y, z, power, doppler) with NaN/Inf rows dropped.

    ``aliases`` overrides the lookup list of ``power`` / ``doppler`` field names
    (DESIGN.md section 3). Missing x, y or z is an :class:`AdapterError`; missing optional
    features are 0 and listed in ``missing``.
    """
    where = _msg_name(msg)
    points = read_points(msg)
    names = points.dtype.names or ()
    for axis in ("x", "y", "z"):
        if axis not in names:
            raise AdapterError(f"{where}: required field {axis!r} is missing (fields: {list(names)})")
    table = dict(DEFAULT_ALIASES)
    if aliases:
        table.update({k: tuple(v) for k, v in aliases.items()})
    out = np.zeros((points.shape[0], 5), dtype=np.float32)
    used, missing = {}, []
    for col, feat in enumerate(FEATURE_NAMES):
        candidates = (feat,) if feat in ("x", "y", "z") else table.get(feat, ())
        src = next((c for c in candidates if c in names), None)
        if src is None:
            missing.append(feat)
            continue
        used[feat] = src
        out[:, col] = _first_column(points, src)  # converts dtype/endianness in one pass
    finite = np.isfinite(out).all(axis=1)
    dropped = int(finite.size - np.count_nonzero(finite))
    if dropped:
        out = out[finite]
    return CloudFeatures(out, dropped, tuple(missing), used)


def _datatype_of(dt: np.dtype, where: str) -> int:
    key = dt.str[1:]
    if key not in _NP_TO_DATATYPE:
        raise AdapterError(f"{where}: numpy type {dt} has no PointField datatype")
    return _NP_TO_DATATYPE[key]


def structured_to_fields(dtype: np.dtype, field_factory: Callable[..., Any]) -> list[Any]:
    """PointFields for a structured dtype; ``field_factory(name=, offset=, datatype=, count=)``."""
    out = []
    for name in dtype.names or ():
        sub, off = dtype.fields[name][:2]
        base, shape = (sub.subdtype if sub.subdtype else (sub, ()))
        count = int(np.prod(shape)) if shape else 1
        out.append(field_factory(name=name, offset=int(off), datatype=_datatype_of(base, name), count=count))
    return out


def numpy_to_pointcloud2(points: np.ndarray, header: Any, msg_factory: Callable[..., Any],
                         field_factory: Callable[..., Any], height: int = 1,
                         data_as: str = "bytes") -> Any:
    """Structured array ``[N]`` (or ``[H, W]``) -> PointCloud2 built with the given factories.

    For rclpy: ``msg_factory=sensor_msgs.msg.PointCloud2``, ``field_factory=PointField``.
    For rosbags: the typestore's classes; pass ``data_as="ndarray"`` (rosbags wants uint8
    arrays). Byte order follows the array's dtype.
    """
    points = np.asarray(points)
    if points.dtype.names is None:
        raise AdapterError("numpy_to_pointcloud2: expected a structured array")
    if points.ndim == 2:
        height = points.shape[0]
    n = points.size
    width = n // height if height else 0
    if height * width != n:
        raise AdapterError(f"numpy_to_pointcloud2: {n} points do not split into {height} rows")
    orders = {points.dtype.fields[nm][0].base.byteorder for nm in points.dtype.names}
    bigendian = ">" in orders or (np.little_endian is False and "=" in orders)
    raw = np.ascontiguousarray(points).reshape(-1)
    buf = raw.view(np.uint8).reshape(-1) if n else np.zeros(0, np.uint8)
    data = buf if data_as == "ndarray" else buf.tobytes()
    fields = structured_to_fields(points.dtype, field_factory)
    return msg_factory(header=header, height=height if n else 1, width=width if n else 0, fields=fields,
                       is_bigendian=bigendian, point_step=points.dtype.itemsize,
                       row_step=points.dtype.itemsize * width, data=data, is_dense=False)
