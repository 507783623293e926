"""sensor_msgs/PointCloud2 <-> numpy, for rclpy and rosbags message objects alike.

Duck typing: a message is anything with ``height, width, fields, is_bigendian, point_step,
row_step, data`` (and ``header``), each field anything with ``name, offset, datatype, count``.
Decoding builds one numpy dtype from the PointFields and takes a zero-copy ``np.frombuffer``
view of ``data`` (in the style of sensor_msgs_py.point_cloud2); no per-point Python.
"""
from __future__ import annotations

import array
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
UINT32_MAX = 2**32 - 1  # height, width, steps, offsets and counts are uint32 in the message
MAX_POINT_BYTES = 2**31 - 1  # numpy's largest dtype (a C int): the bound on point_step and field ends

# DESIGN.md section 3: vendor names of the optional features, in lookup order.
FEATURE_NAMES = ("x", "y", "z", "power", "doppler")
DEFAULT_ALIASES: dict[str, tuple[str, ...]] = {
    "power": ("power", "Power", "rcs", "RCS", "intensity", "snr", "snr_db"),
    "doppler": ("doppler", "Doppler", "velocity", "v", "v_r", "v_doppler_mps"),
}


def _msg_name(msg: Any) -> str:
    try:
        frame = str(msg.header.frame_id)
    except Exception:  # a malformed message must still get a readable error
        frame = "?"
    return f"PointCloud2(frame_id={frame!r})"


def as_byte_buffer(data: Any, where: str) -> np.ndarray:
    """A message's ``data`` as a 1-D uint8 array, without copying where possible.

    rclpy gives ``array.array('B')``, rosbags a uint8 ndarray; bytes, bytearray and
    memoryview work as well, a list of ints costs one copy. Raises :class:`AdapterError`.
    """
    try:
        if isinstance(data, np.ndarray):
            if data.dtype.hasobject or data.dtype.names is not None:
                raise TypeError(f"array of {data.dtype}")
            return np.ascontiguousarray(data).reshape(-1).view(np.uint8)
        if isinstance(data, str):
            raise TypeError("str")
        try:
            return np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)
        except TypeError:
            values = np.asarray(data)  # a sequence of ints (one copy)
        if values.ndim != 1:
            raise TypeError(f"expected a flat sequence of bytes, got shape {values.shape}")
        if values.size == 0:
            return np.zeros(0, np.uint8)
        if values.dtype.kind not in "iu" or int(values.min()) < 0 or int(values.max()) > 255:
            raise ValueError(f"values must be integers 0..255, got {values.dtype}")
        return values.astype(np.uint8)
    except (TypeError, ValueError, OverflowError) as exc:
        raise AdapterError(f"{where}: data is not a byte buffer ({type(data).__name__}: {exc})") from exc


def pointcloud2_dtype(fields: Iterable[Any], point_step: int | None, bigendian: bool = False,
                      where: str = "PointCloud2") -> np.dtype:
    """The structured dtype of one point: each PointField at its offset, itemsize ``point_step``
    (``None``: just past the last field, for empty clouds that leave point_step 0).

    A field with ``count > 1`` becomes a sub-array of that length; a field with ``count == 0``
    occupies nothing and is left out. Every offset, count and size is checked with Python ints
    before numpy sees it. Raises :class:`AdapterError` for unknown datatypes, empty or duplicate
    names, negative offsets, fields that overlap or do not fit ``point_step``, and points larger
    than numpy can describe (:data:`MAX_POINT_BYTES`).
    """
    if point_step is not None and point_step > MAX_POINT_BYTES:
        raise AdapterError(f"{where}: point_step {point_step} is larger than the largest point numpy "
                           f"can describe ({MAX_POINT_BYTES} bytes)")
    names, formats, spans = [], [], []
    order = ">" if bigendian else "<"
    seen: set[str] = set()
    try:
        fields = list(fields)
    except TypeError as exc:
        raise AdapterError(f"{where}: fields is not a list ({exc})") from exc
    for f in fields:
        try:
            name, dt, off, cnt = str(f.name), int(f.datatype), int(f.offset), int(f.count)
        except (AttributeError, TypeError, ValueError, OverflowError) as exc:
            raise AdapterError(f"{where}: a field is not a PointField ({exc})") from exc
        if not name:
            raise AdapterError(f"{where}: a field has an empty name")
        if name in seen:
            raise AdapterError(f"{where}: duplicate field name {name!r}")
        seen.add(name)
        if dt not in DATATYPES:
            raise AdapterError(f"{where}: field {name!r} has unknown datatype {dt}")
        if off < 0 or cnt < 0:
            raise AdapterError(f"{where}: field {name!r} has a negative offset ({off}) or count ({cnt})")
        if cnt == 0:
            continue  # a zero-count field occupies nothing
        size = DATATYPES[dt].itemsize * cnt  # Python ints: no overflow
        if point_step is not None and off + size > point_step:
            raise AdapterError(
                f"{where}: field {name!r} (offset {off}, {size} bytes) does not fit point_step {point_step}")
        if off + size > MAX_POINT_BYTES:
            raise AdapterError(f"{where}: field {name!r} (offset {off}, count {cnt}, {size} bytes) ends past "
                               f"the largest point numpy can describe ({MAX_POINT_BYTES} bytes)")
        base = DATATYPES[dt].newbyteorder(order)
        names.append(name)
        formats.append(base if cnt == 1 else np.dtype((base, (cnt,))))
        spans.append((off, off + size, name))
    spans_sorted = sorted(spans)
    for (_, end, a), (start, _, b) in zip(spans_sorted, spans_sorted[1:]):
        if start < end:
            raise AdapterError(f"{where}: fields {a!r} and {b!r} overlap (bytes {start}..{end - 1})")
    itemsize = point_step if point_step is not None else max((s[1] for s in spans), default=0)
    return np.dtype({"names": names, "formats": formats, "offsets": [s[0] for s in spans], "itemsize": itemsize})


def _layout(msg: Any, where: str) -> tuple[int, int, int, int, bool, list, Any]:
    try:
        height, width = int(msg.height), int(msg.width)
        point_step, row_step = int(msg.point_step), int(msg.row_step)
        fields = list(msg.fields)
        bigendian = bool(msg.is_bigendian)
        data = msg.data
    except (AttributeError, TypeError, ValueError, OverflowError) as exc:
        raise AdapterError(f"{where}: not a PointCloud2 ({exc})") from exc
    if not all(0 <= v <= UINT32_MAX for v in (height, width, point_step, row_step)):
        raise AdapterError(f"{where}: height/width/point_step/row_step must be uint32, got "
                           f"{height}/{width}/{point_step}/{row_step}")
    return height, width, point_step, row_step, bigendian, fields, data


def read_points(msg: Any, organized: bool = False) -> np.ndarray:
    """PointCloud2 -> structured array ``[height * width]`` (``[height, width]`` with
    ``organized=True``), one field per PointField, in the cloud's own byte order.

    A zero-copy view of ``msg.data`` (point_step padding is skipped by the dtype, row_step
    padding by the row stride); only the flat result of a cloud with row padding is gathered
    (one vectorized copy). Every view lies inside the buffer: ``data`` shorter than
    ``height * row_step`` is an error. Raises :class:`AdapterError` naming the problem.
    """
    where = _msg_name(msg)
    height, width, point_step, row_step, bigendian, fields, data = _layout(msg, where)
    n = height * width
    if n and point_step == 0:
        raise AdapterError(f"{where}: point_step is 0 for a non-empty cloud ({height}x{width})")
    dtype = pointcloud2_dtype(fields, None if n == 0 and point_step == 0 else point_step, bigendian, where)
    if n == 0:
        return np.zeros((height, width) if organized else 0, dtype=dtype)
    if row_step < width * point_step:
        raise AdapterError(f"{where}: row_step {row_step} < width {width} * point_step {point_step}")
    buf = as_byte_buffer(data, where)
    if buf.size < height * row_step:
        raise AdapterError(f"{where}: data has {buf.size} bytes, height {height} * row_step {row_step} "
                           f"needs {height * row_step}")
    # ndarray with explicit strides: a view, bounds checked above; padding is never read.
    grid = np.ndarray(shape=(height, width), dtype=dtype, buffer=buf, offset=0,
                      strides=(row_step, point_step))
    if organized:
        return grid
    return grid.reshape(n)  # a view when rows are contiguous, one gather otherwise


@dataclass(frozen=True)
class PointLimits:
    """Physical ranges of a radar point; :func:`pointcloud2_to_features` drops rows outside.

    Attributes:
        max_range_m: largest Euclidean distance of x, y, z from the origin of the cloud's frame (m).
        power_range: ``(min, max)`` power in the sensor's own unit (dB SNR, dBsm or linear).
        doppler_abs_max: largest |Doppler| (radial speed, m/s).
    All bounds are inclusive and within +-1e18 (the rows are compared in float32, where the
    square of max_range_m must fit too), so a row within them is finite.
    """

    max_range_m: float = 1000.0
    power_range: tuple[float, float] = (-1e4, 1e4)
    doppler_abs_max: float = 200.0

    def __post_init__(self):
        try:
            rng, dop = float(self.max_range_m), float(self.doppler_abs_max)
            lo, hi = (float(v) for v in self.power_range)
        except (TypeError, ValueError, OverflowError) as exc:
            raise AdapterError(f"PointLimits: max_range_m and doppler_abs_max must be numbers, power_range "
                               f"(min, max), got {self!r} ({exc})") from exc
        if not (0 < rng <= 1e18 and 0 <= dop <= 1e18 and -1e18 <= lo <= hi <= 1e18):
            raise AdapterError(f"PointLimits: need 0 < max_range_m, 0 <= doppler_abs_max and power_range "
                               f"min <= max, all within 1e18, got {rng}, {dop}, ({lo}, {hi})")
        object.__setattr__(self, "max_range_m", rng)  # frozen: normalise once, here
        object.__setattr__(self, "doppler_abs_max", dop)
        object.__setattr__(self, "power_range", (lo, hi))

    def mask(self, features: np.ndarray, origin: Sequence[float] | None = None) -> np.ndarray:
        """``[N]`` bool: rows of ``features [N, 5]`` (x y z power doppler) within the limits, compared
        in the features' float type; NaN/Inf rows are False. ``origin``: the sensor's xyz in the
        points' frame (default 0)."""
        lo, hi = self.power_range
        shift = 0.0 if origin is None else max(abs(float(v)) for v in origin)
        r2 = self.max_range_m * self.max_range_m
        with np.errstate(over="ignore", invalid="ignore"):  # a square beyond float32 is inf: out of range
            if features.shape[0]:
                # Every value inside one box that lies within all limits: no row to check, two
                # flat reductions instead of a dozen strided passes (NaN/Inf fail the test).
                low, high = float(features.min()), float(features.max())
                box = max(-low, high) + shift  # |every value| <= box; the margin covers float32 rounding
                if (lo <= low and high <= hi and box - shift <= self.doppler_abs_max
                        and 3 * box * box <= r2 * (1 - 1e-5)):
                    return np.ones(features.shape[0], bool)
            x, y, z, power, doppler = (features[:, k] for k in range(5))
            if origin is not None:  # Python floats keep the columns' own type
                x, y, z = x - float(origin[0]), y - float(origin[1]), z - float(origin[2])
            keep = x * x + y * y + z * z <= r2
            keep &= power >= lo
            keep &= power <= hi
            keep &= np.abs(doppler) <= self.doppler_abs_max
        return keep


DEFAULT_LIMITS = PointLimits()


@dataclass
class CloudFeatures:
    """Result of :func:`pointcloud2_to_features`.

    Attributes:
        features: ``[N, 5]`` float32 x, y, z, power, doppler (the cloud's frame; metres, the
            vendor's power unit, m/s), every row finite and within the :class:`PointLimits`.
        dropped_nonfinite: rows removed because one of the five values was NaN or Inf.
        missing: optional features absent from the cloud (their column is 0).
        source_fields: feature name -> the cloud's field name it was read from.
        extra: requested extra field name -> ``[N]`` array aligned with ``features`` rows (the
            same rows dropped), in the field's own type, native byte order (a uint32
            SemanticKITTI label keeps its instance bits exactly). Fields the cloud lacks are absent.
        dropped_out_of_range: finite rows removed because they lie outside the limits.
    """

    features: np.ndarray
    dropped_nonfinite: int = 0
    missing: tuple[str, ...] = ()
    source_fields: dict[str, str] = field(default_factory=dict)
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    dropped_out_of_range: int = 0


def resolve_feature_fields(names: Sequence[str], aliases: dict[str, Sequence[str]] | None = None,
                           where: str = "PointCloud2") -> tuple[dict[str, str], tuple[str, ...]]:
    """Map FEATURE_NAMES to a cloud's field names: ``({feature: field}, missing)``.

    x, y, z must be present by those names; power and doppler take the first match of
    their alias list (:data:`DEFAULT_ALIASES`, overridden per key by ``aliases``).
    """
    for axis in ("x", "y", "z"):
        if axis not in names:
            raise AdapterError(f"{where}: required field {axis!r} is missing (fields: {list(names)})")
    table = dict(DEFAULT_ALIASES)
    if aliases:
        table.update({k: tuple(v) for k, v in aliases.items()})
    used, missing = {}, []
    for feat in FEATURE_NAMES:
        candidates = (feat,) if feat in ("x", "y", "z") else table.get(feat, ())
        src = next((c for c in candidates if c in names), None)
        if src is None:
            missing.append(feat)
        else:
            used[feat] = src
    return used, tuple(missing)


def _extra_fields(points: np.ndarray, extra: Sequence[str], where: str) -> dict[str, np.ndarray]:
    """Copies of the requested fields present in ``points`` (first element of a ``count > 1``
    field), native byte order, original type: no float conversion, so integer ids stay exact."""
    if isinstance(extra, str):
        raise AdapterError(f"{where}: extra must be a sequence of field names, got the string {extra!r}")
    names = points.dtype.names or ()
    out = {}
    for name in extra:
        if not isinstance(name, str):
            raise AdapterError(f"{where}: extra field names must be strings, got {name!r}")
        if name in names:
            src = points[name]
            src = src[:, 0] if src.ndim > 1 else src
            out[name] = src.astype(src.dtype.newbyteorder("="), copy=True)  # the message buffer may be reused
    return out


def pointcloud2_to_features(msg: Any, aliases: dict[str, Sequence[str]] | None = None,
                            extra: Sequence[str] = (), limits: PointLimits | None = None) -> CloudFeatures:
    """PointCloud2 -> ``[N, 5]`` float32 (x, y, z, power, doppler), NaN/Inf rows and rows
    outside ``limits`` dropped and counted.

    ``aliases`` overrides the lookup list of ``power`` / ``doppler`` field names
    (DESIGN.md section 3). A field with ``count > 1`` contributes its first element. Missing
    x, y or z is an :class:`AdapterError` (except for an empty cloud with no fields at all,
    e.g. a default-constructed message, which gives ``[0, 5]``); missing optional features
    are 0 and listed in ``missing``. Values too large for float32 become Inf and are dropped.
    ``limits``: :class:`PointLimits` (None: :data:`DEFAULT_LIMITS`, 1 km, power +-1e4, 200 m/s).
    ``extra``: names of further per-point fields (e.g. ``("label",)``) returned in
    ``CloudFeatures.extra`` row-aligned with ``features``; a name the cloud lacks is left out.
    """
    where = _msg_name(msg)
    limits = DEFAULT_LIMITS if limits is None else limits
    if not isinstance(limits, PointLimits):
        raise AdapterError(f"{where}: limits must be a msg_adapters.PointLimits, got {type(limits).__name__}")
    points = read_points(msg)
    names = points.dtype.names or ()
    if points.size == 0 and not names:
        return CloudFeatures(np.zeros((0, 5), np.float32), 0, FEATURE_NAMES[3:], {},
                             _extra_fields(points, extra, where) if extra else {})
    used, missing = resolve_feature_fields(names, aliases, where)
    out = np.empty((points.shape[0], 5), dtype=np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # float64 -> float32 overflow is dropped below
        for col, feat in enumerate(FEATURE_NAMES):
            if feat in used:
                src = points[used[feat]]
                out[:, col] = src[:, 0] if src.ndim > 1 else src  # converts type and byte order in one pass
            else:
                out[:, col] = 0.0
    more = _extra_fields(points, extra, where) if extra else {}
    keep = limits.mask(out)
    kept = int(np.count_nonzero(keep))
    if kept == keep.size:  # the common case: no row to drop, no copy
        return CloudFeatures(out, 0, missing, used, more)
    fin = np.isfinite(out)
    rows = fin[:, 0] & fin[:, 1] & fin[:, 2] & fin[:, 3] & fin[:, 4]  # 4x faster than all(axis=1)
    finite = int(np.count_nonzero(rows))
    return CloudFeatures(out[keep], keep.size - finite, missing, used, {k: v[keep] for k, v in more.items()},
                         finite - kept)


def _datatype_of(dt: np.dtype, name: str) -> int:
    key = dt.str[1:]
    if dt.names is not None or key not in _NP_TO_DATATYPE:
        raise AdapterError(f"numpy_to_pointcloud2: field {name!r} has type {dt}, which has no PointField "
                           f"datatype (use int8/16/32, uint8/16/32, float32/64)")
    return _NP_TO_DATATYPE[key]


def structured_to_fields(dtype: np.dtype, field_factory: Callable[..., Any]) -> list[Any]:
    """PointFields for a structured dtype; ``field_factory(name=, offset=, datatype=, count=)``.

    A sub-array field of shape ``s`` becomes one PointField with ``count = prod(s)``.
    """
    out = []
    for name in dtype.names or ():
        sub, off = dtype.fields[name][:2]
        base, shape = (sub.subdtype if sub.subdtype else (sub, ()))
        count = int(np.prod(shape)) if shape else 1
        out.append(field_factory(name=name, offset=int(off), datatype=_datatype_of(base, name), count=count))
    return out


def fill_uint8(buf: np.ndarray, msg_factory: Any, data_as: str = "auto") -> Any:
    """A uint8 ``[n]`` buffer in the form a message class's ``uint8[]`` field wants.

    ``data_as``: ``"ndarray"`` (rosbags classes need it for CDR), ``"array"``
    (``array.array('B')``: rclpy takes it without a per-element check), ``"bytes"``, or
    ``"auto"``: ndarray for rosbags classes (they carry ``__msgtype__``), array otherwise.
    """
    if data_as == "auto":
        data_as = "ndarray" if hasattr(msg_factory, "__msgtype__") else "array"
    if data_as == "ndarray":
        return buf
    if data_as == "array":
        out = array.array("B")
        out.frombytes(buf)  # one memcpy; array.array('B', bytes) would be two
        return out
    if data_as == "bytes":
        return buf.tobytes()
    raise AdapterError(f"data_as must be 'auto', 'ndarray', 'array' or 'bytes', got {data_as!r}")


def numpy_to_pointcloud2(points: np.ndarray, header: Any, msg_factory: Callable[..., Any] | None = None,
                         field_factory: Callable[..., Any] | None = None, height: int = 1,
                         data_as: str = "auto", classes: Any = None) -> Any:
    """Structured array ``[N]`` (or organized ``[H, W]``) -> PointCloud2.

    The point layout is the array's dtype as it is: field offsets, padding (``itemsize`` >
    the fields) and byte order (all fields must share one) go into the message unchanged, so
    ``read_points`` of the result gives back the same array. ``height`` splits a flat array
    into rows. Message classes come from ``classes`` (:func:`msg_adapters.rclpy_classes` or
    :func:`msg_adapters.rosbags_classes`) or explicitly:
    rclpy ``msg_factory=sensor_msgs.msg.PointCloud2, field_factory=sensor_msgs.msg.PointField``;
    rosbags ``typestore.types['sensor_msgs/msg/PointCloud2']`` and ``.../PointField``.
    ``header`` is a Header of the same flavour. See :func:`fill_uint8` for ``data_as``.
    """
    if classes is not None:
        msg_factory = msg_factory or classes.PointCloud2
        field_factory = field_factory or classes.PointField
    if msg_factory is None or field_factory is None:
        raise AdapterError("numpy_to_pointcloud2: give classes= or msg_factory= and field_factory=")
    points = np.asarray(points)
    if points.dtype.names is None:
        raise AdapterError(f"numpy_to_pointcloud2: expected a structured array, got dtype {points.dtype}")
    if points.ndim == 2:
        height = points.shape[0]
    elif points.ndim != 1:
        raise AdapterError(f"numpy_to_pointcloud2: expected [N] or [H, W] points, got shape {points.shape}")
    n = points.size
    if height < 1 or n % height:
        raise AdapterError(f"numpy_to_pointcloud2: {n} points do not split into {height} rows")
    width = n // height
    orders = {points.dtype.fields[nm][0].base.byteorder for nm in points.dtype.names} - {"|"}
    orders = {("<" if np.little_endian else ">") if o == "=" else o for o in orders}
    if len(orders) > 1:
        raise AdapterError("numpy_to_pointcloud2: fields mix little- and big-endian types")
    fields = structured_to_fields(points.dtype, field_factory)
    raw = np.ascontiguousarray(points).reshape(-1)
    buf = raw.view(np.uint8).reshape(-1) if n else np.zeros(0, np.uint8)
    return msg_factory(header=header, height=height if n else 1, width=width if n else 0, fields=fields,
                       is_bigendian=orders == {">"}, point_step=int(points.dtype.itemsize),
                       row_step=int(points.dtype.itemsize * width), data=fill_uint8(buf, msg_factory, data_as),
                       is_dense=False)
