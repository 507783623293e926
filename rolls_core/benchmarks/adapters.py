"""``rolls bench --suite adapters``: message adapter speed.

Decode a 100,000-point radar cloud to the ``[N, 5]`` features and build a 512 x 512
OccupancyGrid (rclpy class), timed beside naive references in the same process: a
per-point ``struct.unpack_from`` decoder (what ROS 1 ``sensor_msgs.point_cloud2.read_points``
does) and a ``tolist()`` grid fill. Targets: decode <= 2 ms, grid build <= 1 ms, decode
>= 100x faster than the naive decoder.
"""
from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np

from msg_adapters import (
    DATATYPES,
    FEATURE_NAMES,
    numpy_to_image,
    numpy_to_occupancy_grid,
    numpy_to_pointcloud2,
    pointcloud2_to_features,
    rclpy_classes,
    rosbags_classes,
    resolve_feature_fields,
)

from . import measure
from ..grid import GridSpec

N_POINTS = 100_000
GRID_SIDE = 512
DECODE_TARGET_MS, GRID_TARGET_MS, SPEEDUP_TARGET = 2.0, 1.0, 100.0

# Radar layouts decoded: the simulator's packed x y z power doppler, and the TI mmWave
# driver's 32-byte PCL point (x y z _ intensity velocity _ _).
LAYOUTS = {
    "sim x y z power doppler (20 B)": np.dtype([(n, "<f4") for n in FEATURE_NAMES]),
    "TI mmWave x y z intensity velocity (32 B)": np.dtype(
        {"names": ["x", "y", "z", "intensity", "velocity"], "formats": ["<f4"] * 5,
         "offsets": [0, 4, 8, 16, 20], "itemsize": 32}),
}

_STRUCT_CHAR = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}


def radar_cloud(dtype: np.dtype, n: int, seed: int = 0) -> np.ndarray:
    """``[n]`` structured points: a radar's field of view out to 100 m, power in dB, doppler m/s."""
    rng = np.random.default_rng(seed)
    pts = np.zeros(n, dtype)
    r, az, el = rng.uniform(1, 100, n), rng.uniform(-1, 1, n), rng.uniform(-0.2, 0.2, n)
    pts["x"], pts["y"], pts["z"] = r * np.cos(az) * np.cos(el), r * np.sin(az) * np.cos(el), r * np.sin(el)
    names = dtype.names
    pts[names[3]], pts[names[4]] = rng.uniform(0, 40, n), rng.uniform(-20, 20, n)
    return pts


def naive_features(msg: Any) -> np.ndarray:
    """Reference decoder: one ``struct.unpack_from`` per point, NaN/Inf points skipped (ROS 1 style)."""
    fields = sorted(msg.fields, key=lambda f: f.offset)
    fmt, pos, order = ">" if msg.is_bigendian else "<", 0, []
    for f in fields:
        fmt += "x" * (f.offset - pos) + _STRUCT_CHAR[f.datatype] * f.count
        pos = f.offset + DATATYPES[f.datatype].itemsize * f.count
        order += [f.name] + [None] * (f.count - 1)
    unpack = struct.Struct(fmt).unpack_from
    used, _ = resolve_feature_fields([f.name for f in fields])
    cols = [order.index(used[feat]) if feat in used else None for feat in FEATURE_NAMES]
    data = bytes(msg.data)
    out = []
    for v in range(msg.height):
        for u in range(msg.width):
            p = unpack(data, v * msg.row_step + u * msg.point_step)
            row = [p[c] if c is not None else 0.0 for c in cols]
            if all(math.isfinite(x) for x in row):
                out.append(row)
    return np.array(out, dtype=np.float32).reshape(-1, 5)


def naive_occupancy_grid(grid: np.ndarray, spec: GridSpec, header: Any, classes: Any) -> Any:
    """Reference grid build: the same message filled with ``tolist()``."""
    msg = numpy_to_occupancy_grid(grid[:1, :1], None, header, classes, resolution=spec.voxel[0],
                                  origin=spec.lower[:2])
    msg.info.width, msg.info.height = grid.shape
    msg.data = grid.T.reshape(-1).tolist()
    return msg


def run(quick: bool) -> dict:
    runs, naive_runs = (30, 2) if quick else (300, 7)
    live, bag = rclpy_classes(), rosbags_classes()
    header = live.header("radar", (1, 0))
    rows = []
    for name, dtype in LAYOUTS.items():
        msg = numpy_to_pointcloud2(radar_cloud(dtype, N_POINTS), header, classes=live)
        ours = pointcloud2_to_features(msg).features
        ref = naive_features(msg)
        if not np.array_equal(ours, ref):  # a benchmark of a wrong decoder is worthless
            raise AssertionError(f"{name}: adapter and naive decoder disagree")
        fast = measure(lambda: pointcloud2_to_features(msg), runs=runs)
        slow = measure(lambda: naive_features(msg), runs=naive_runs, warmup=1)
        rows.append({"case": f"decode {N_POINTS} pts, {name}", "p50_ms": fast["p50_ms"], "p99_ms": fast["p99_ms"],
                     "runs": fast["runs"], "target_ms": DECODE_TARGET_MS, "naive_p50_ms": slow["p50_ms"],
                     "speedup": slow["p50_ms"] / fast["p50_ms"]})

    spec = GridSpec(x_range=(0.0, GRID_SIDE * 0.4), y_range=(-GRID_SIDE * 0.2, GRID_SIDE * 0.2), voxel_size=0.4)
    grid = np.random.default_rng(1).integers(-1, 101, spec.bev_shape).astype(np.int8)
    hdr = live.header("lidar", (1, 0))
    fast = measure(lambda: numpy_to_occupancy_grid(grid, spec, hdr, live), runs=runs)
    slow = measure(lambda: naive_occupancy_grid(grid, spec, hdr, live), runs=max(naive_runs, 5), warmup=1)
    rows.append({"case": f"OccupancyGrid {GRID_SIDE}x{GRID_SIDE} (rclpy)", "p50_ms": fast["p50_ms"],
                 "p99_ms": fast["p99_ms"], "runs": fast["runs"], "target_ms": GRID_TARGET_MS,
                 "naive_p50_ms": slow["p50_ms"], "speedup": slow["p50_ms"] / fast["p50_ms"]})
    bag_hdr = bag.header("lidar", (1, 0))
    t = measure(lambda: numpy_to_occupancy_grid(grid, spec, bag_hdr, bag), runs=runs)
    rows.append({"case": f"OccupancyGrid {GRID_SIDE}x{GRID_SIDE} (rosbags)", "p50_ms": t["p50_ms"],
                 "p99_ms": t["p99_ms"], "runs": t["runs"]})
    height = np.random.default_rng(2).uniform(-3, 3, spec.bev_shape).astype(np.float32)
    t = measure(lambda: numpy_to_image(height, "32FC1", hdr, live), runs=runs)
    rows.append({"case": f"Image 32FC1 {GRID_SIDE}x{GRID_SIDE} (rclpy)", "p50_ms": t["p50_ms"],
                 "p99_ms": t["p99_ms"], "runs": t["runs"]})

    decode, build = rows[0], rows[len(LAYOUTS)]
    met = {"decode": decode["p50_ms"] <= DECODE_TARGET_MS, "grid_build": build["p50_ms"] <= GRID_TARGET_MS,
           "speedup": min(r["speedup"] for r in rows[:len(LAYOUTS)]) >= SPEEDUP_TARGET}
    notes = [f"targets: decode <= {DECODE_TARGET_MS} ms, grid build <= {GRID_TARGET_MS} ms, "
             f"decode >= {SPEEDUP_TARGET:.0f}x naive; met: {met}"]
    return {"table": rows, "targets_met": met, "notes": notes}
