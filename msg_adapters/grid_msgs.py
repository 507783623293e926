"""numpy <-> nav_msgs/OccupancyGrid and sensor_msgs/Image on the occupancy grid's cells.

Cell geometry (one convention for both message types, DESIGN.md section 7):
a BEV array ``grid[X, Y]`` is indexed ``grid[i, j]`` with ``i`` along +x and ``j`` along +y
of ``grid_frame``; cell (i, j) spans ``[x_min + i*res, x_min + (i+1)*res) x
[y_min + j*res, y_min + (j+1)*res)``. In the message the cells are row-major from cell
(0, 0) with x along the columns: ``data[j * X + i] = grid[i, j]``, ``width = X``,
``height = Y``, and the OccupancyGrid ``origin`` is the pose of the corner
``(x_min, y_min)`` of cell (0, 0) (identity orientation). An Image uses the same memory
layout: pixel row ``j``, column ``i`` holds cell (i, j), so a height Image and the
OccupancyGrid of one frame overlay cell for cell. In numpy terms the message holds
``grid.T`` in C order; the decoders hand back ``grid[X, Y]`` as a transposed view.

The grid geometry comes from anything GridSpec-like (duck typing; msg_adapters does not
import rolls_core): ``lower`` (``[>=2]`` metres, x_min and y_min), ``voxel`` (``[>=2]``
metres, vx == vy) and ``bev_shape`` (``(X, Y)``), or from explicit ``resolution`` and
``origin`` arguments. Builders take ``classes=`` (:func:`msg_adapters.rclpy_classes` or
:func:`msg_adapters.rosbags_classes`) and fill data in bulk (``array.array`` for rclpy,
ndarray for rosbags), never with ``tolist()``.
"""
from __future__ import annotations

import array
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import AdapterError
from .pointcloud2 import UINT32_MAX, as_byte_buffer

# encoding -> (numpy base type, channels). The builders and decoders share this table.
IMAGE_ENCODINGS: dict[str, tuple[np.dtype, int]] = {
    "32FC1": (np.dtype("f4"), 1), "64FC1": (np.dtype("f8"), 1),
    "mono8": (np.dtype("u1"), 1), "8UC1": (np.dtype("u1"), 1),
    "mono16": (np.dtype("u2"), 1), "16UC1": (np.dtype("u2"), 1),
    "rgb8": (np.dtype("u1"), 3), "bgr8": (np.dtype("u1"), 3), "8UC3": (np.dtype("u1"), 3),
}


def _geometry(spec: Any, resolution: float | None, origin: Any, shape: tuple[int, ...],
              where: str) -> tuple[float, tuple[float, float, float]]:
    """(resolution m, origin xyz m) from a GridSpec-like ``spec`` and/or explicit values."""
    if spec is not None:
        try:
            lower = np.asarray(spec.lower, dtype=np.float64).reshape(-1)
            voxel = np.asarray(spec.voxel, dtype=np.float64).reshape(-1)
            bev = tuple(int(v) for v in spec.bev_shape)
        except (AttributeError, TypeError, ValueError, OverflowError) as exc:
            raise AdapterError(f"{where}: spec must have lower, voxel and bev_shape ({exc})") from exc
        if lower.size < 2 or voxel.size < 2:
            raise AdapterError(f"{where}: spec.lower and spec.voxel need x and y, got {lower}, {voxel}")
        if bev != tuple(shape[:2]):
            raise AdapterError(f"{where}: array shape {tuple(shape[:2])} != spec.bev_shape {bev}")
        if not np.isclose(voxel[0], voxel[1], rtol=1e-9, atol=0):
            raise AdapterError(f"{where}: one resolution needs vx == vy, got {voxel[0]:g} and {voxel[1]:g}")
        resolution = float(voxel[0]) if resolution is None else resolution
        origin = (float(lower[0]), float(lower[1])) if origin is None else origin
    if resolution is None or origin is None:
        raise AdapterError(f"{where}: give a GridSpec-like spec or both resolution and origin")
    try:
        resolution = float(resolution)
        o = [float(v) for v in origin]
    except (TypeError, ValueError, OverflowError) as exc:
        raise AdapterError(f"{where}: resolution must be a number and origin (x, y[, z]) ({exc})") from exc
    if len(o) not in (2, 3) or not all(np.isfinite(o)):
        raise AdapterError(f"{where}: origin must be finite (x, y) or (x, y, z), got {origin!r}")
    if not (np.isfinite(resolution) and resolution > 0):
        raise AdapterError(f"{where}: resolution must be positive, got {resolution!r}")
    return resolution, (o[0], o[1], o[2] if len(o) == 3 else 0.0)


def _fill(raw: np.ndarray, typecode: str, classes: Any) -> Any:
    """C-ordered bytes of ``raw`` in the form the flavour's ``int8[]``/``uint8[]`` field takes."""
    if classes.data_as == "ndarray":
        return np.ascontiguousarray(raw).reshape(-1)
    out = array.array(typecode)
    out.frombytes(np.ascontiguousarray(raw))  # one transposing copy + one memcpy
    return out


def numpy_to_occupancy_grid(grid: np.ndarray, spec: Any, header: Any, classes: Any, *,
                            resolution: float | None = None, origin: Any = None) -> Any:
    """``grid[X, Y]`` (int8 or any integer type, values 0..100 or -1 unknown) -> OccupancyGrid.

    ``spec``: GridSpec-like (``lower``, ``voxel``, ``bev_shape``) or None with explicit
    ``resolution`` (m) and ``origin`` ((x, y) or (x, y, z) of the corner of cell (0, 0), in
    ``header.frame_id``; z defaults to 0, the plane the map is drawn in). ``header``: a
    Header of the flavour of ``classes`` (``classes.header(frame_id, stamp)``);
    ``info.map_load_time`` is its stamp. Layout: ``data[j * X + i] = grid[i, j]``.
    """
    where = "OccupancyGrid"
    grid = np.asarray(grid)
    if grid.ndim != 2:
        raise AdapterError(f"{where}: expected a [X, Y] grid, got shape {grid.shape}")
    if grid.dtype.kind not in "iu":
        raise AdapterError(f"{where}: expected an integer grid (0..100, -1 unknown), got {grid.dtype}")
    if grid.size and (int(grid.min()) < -1 or int(grid.max()) > 100):
        raise AdapterError(f"{where}: values must be 0..100 or -1, got {int(grid.min())}..{int(grid.max())}")
    res, (ox, oy, oz) = _geometry(spec, resolution, origin, grid.shape, where)
    X, Y = grid.shape
    pose = classes.Pose(position=classes.Point(x=ox, y=oy, z=oz),
                        orientation=classes.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
    info = classes.MapMetaData(map_load_time=classes.time(header.stamp), resolution=res, width=int(X),
                               height=int(Y), origin=pose)
    data = _fill(grid.astype(np.int8, copy=False).T, "b", classes)
    return classes.OccupancyGrid(header=header, info=info, data=data)


@dataclass
class OccupancyGridArray:
    """Result of :func:`occupancy_grid_to_numpy`.

    Attributes:
        grid: ``[X, Y]`` int8, ``grid[i, j] = data[j * X + i]`` (a transposed view of the data).
        resolution: cell edge in metres.
        origin: ``(x, y, z)`` metres, the corner of cell (0, 0) in ``frame_id``.
        orientation: ``(x, y, z, w)`` quaternion of the origin pose (identity from our builder).
        frame_id, stamp: from the header; ``stamp`` is ``(sec, nanosec)``.
    """

    grid: np.ndarray
    resolution: float
    origin: tuple[float, float, float]
    orientation: tuple[float, float, float, float]
    frame_id: str
    stamp: tuple[int, int]


def _header_of(msg: Any) -> tuple[str, tuple[int, int]]:
    try:
        return str(msg.header.frame_id), (int(msg.header.stamp.sec), int(msg.header.stamp.nanosec))
    except (AttributeError, TypeError, ValueError):
        return "?", (0, 0)


def occupancy_grid_to_numpy(msg: Any) -> OccupancyGridArray:
    """OccupancyGrid (rclpy or rosbags) -> :class:`OccupancyGridArray` (``grid[X, Y]`` int8)."""
    frame, stamp = _header_of(msg)
    where = f"OccupancyGrid(frame_id={frame!r})"
    try:
        info = msg.info
        X, Y, res = int(info.width), int(info.height), float(info.resolution)
        p, q = info.origin.position, info.origin.orientation
        origin = (float(p.x), float(p.y), float(p.z))
        orientation = (float(q.x), float(q.y), float(q.z), float(q.w))
        data = msg.data
    except (AttributeError, TypeError, ValueError, OverflowError) as exc:
        raise AdapterError(f"{where}: not an OccupancyGrid ({exc})") from exc
    if not (0 <= X <= UINT32_MAX and 0 <= Y <= UINT32_MAX):
        raise AdapterError(f"{where}: width/height must be uint32, got {X}/{Y}")
    buf = as_byte_buffer(data, where).view(np.int8)
    if buf.size != X * Y:
        raise AdapterError(f"{where}: data has {buf.size} cells, width {X} * height {Y} = {X * Y}")
    return OccupancyGridArray(buf.reshape(Y, X).T, res, origin, orientation, frame, stamp)


def numpy_to_image(pixels: np.ndarray, encoding: str, header: Any, classes: Any, layout: str = "grid") -> Any:
    """Array -> sensor_msgs/Image (little-endian, rows unpadded).

    ``layout="grid"``: ``pixels[X, Y]`` (``[X, Y, 3]`` for 3-channel encodings) on the grid's
    cells, written as ``height = Y`` rows of ``width = X`` (pixel row j, column i = cell
    (i, j), the OccupancyGrid layout). ``layout="image"``: ``pixels[H, W(, 3)]`` as is.
    Encodings: ``32FC1`` (any float array, e.g. a height map in metres), ``mono8`` (class
    ids 0..255), ``rgb8`` (colours), and the others of :data:`IMAGE_ENCODINGS`. Values
    outside the encoding's range (integers beyond its type, float64 beyond float32) are an
    error, not wrapped or made inf.
    """
    where = f"Image({encoding})"
    if encoding not in IMAGE_ENCODINGS:
        raise AdapterError(f"{where}: unsupported encoding (supported: {sorted(IMAGE_ENCODINGS)})")
    base, channels = IMAGE_ENCODINGS[encoding]
    pixels = np.asarray(pixels)
    want = 2 if channels == 1 else 3
    if pixels.ndim != want or (channels > 1 and pixels.shape[2] != channels):
        raise AdapterError(f"{where}: expected {'[X, Y]' if want == 2 else f'[X, Y, {channels}]'} "
                           f"({layout} layout), got shape {pixels.shape}")
    if base.kind == "f":
        if pixels.dtype.kind not in "fiu":
            raise AdapterError(f"{where}: expected a real array, got {pixels.dtype}")
    else:
        if pixels.dtype.kind not in "iu":
            raise AdapterError(f"{where}: expected an integer array, got {pixels.dtype}")
        info = np.iinfo(base)
        if pixels.size and (int(pixels.min()) < info.min or int(pixels.max()) > info.max):
            raise AdapterError(f"{where}: values {int(pixels.min())}..{int(pixels.max())} do not fit {base}")
    if layout == "grid":
        rows = pixels.swapaxes(0, 1)
    elif layout == "image":
        rows = pixels
    else:
        raise AdapterError(f"{where}: layout must be 'grid' or 'image', got {layout!r}")
    try:
        with np.errstate(over="raise", invalid="ignore"):  # a float64 beyond float32 would become inf
            rows = rows.astype(base.newbyteorder("<"), copy=False)
    except FloatingPointError as exc:
        raise AdapterError(f"{where}: values do not fit {base} ({exc})") from exc
    H, W = rows.shape[:2]
    step = W * channels * base.itemsize
    return classes.Image(header=header, height=int(H), width=int(W), encoding=encoding, is_bigendian=0,
                         step=int(step), data=_fill(rows.view(np.uint8) if rows.flags.c_contiguous
                                                    else np.ascontiguousarray(rows).view(np.uint8), "B", classes))


def image_to_numpy(msg: Any, layout: str = "grid") -> np.ndarray:
    """sensor_msgs/Image -> array, a view of the data where possible.

    ``layout="grid"``: ``[X, Y(, C)]`` with ``X = width``, ``Y = height`` (cell (i, j) =
    pixel row j, column i); ``layout="image"``: ``[height, width(, C)]``. Honours ``step``
    (row padding) and ``is_bigendian``; the dtype is the encoding's (float32 for 32FC1).
    """
    frame, _ = _header_of(msg)
    try:
        encoding = str(msg.encoding)
        H, W, step = int(msg.height), int(msg.width), int(msg.step)
        bigendian = bool(msg.is_bigendian)
        data = msg.data
    except (AttributeError, TypeError, ValueError, OverflowError) as exc:
        raise AdapterError(f"Image(frame_id={frame!r}): not an Image ({exc})") from exc
    where = f"Image(frame_id={frame!r}, encoding={encoding!r})"
    if encoding not in IMAGE_ENCODINGS:
        raise AdapterError(f"{where}: unsupported encoding (supported: {sorted(IMAGE_ENCODINGS)})")
    if layout not in ("grid", "image"):
        raise AdapterError(f"{where}: layout must be 'grid' or 'image', got {layout!r}")
    base, channels = IMAGE_ENCODINGS[encoding]
    if not all(0 <= v <= UINT32_MAX for v in (H, W, step)):
        raise AdapterError(f"{where}: height/width/step must be uint32, got {H}/{W}/{step}")
    row_bytes = W * channels * base.itemsize
    if H and W and step < row_bytes:
        raise AdapterError(f"{where}: step {step} < width {W} * {channels * base.itemsize} bytes")
    buf = as_byte_buffer(data, where)
    if buf.size < H * step:
        raise AdapterError(f"{where}: data has {buf.size} bytes, height {H} * step {step} needs {H * step}")
    dt = base.newbyteorder(">" if bigendian else "<")
    if H == 0 or W == 0:
        img = np.zeros((H, W, channels), dt)
    else:
        img = np.ndarray(shape=(H, W, channels), dtype=dt, buffer=buf,
                         strides=(step, channels * base.itemsize, base.itemsize))
    img = img[..., 0] if channels == 1 else img
    return img.swapaxes(0, 1) if layout == "grid" else img
