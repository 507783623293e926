"""Property and fuzz tests of the PointCloud2 adapter.

* hypothesis round trips numpy -> PointCloud2 -> numpy over random dtypes and layouts
  (all 8 types, count > 1, gaps and point_step padding, both byte orders, organized clouds,
  row_step padding) for rclpy messages and rosbags messages, also through CDR;
* the features agree with an independent per-point ``struct`` reference decoder;
* thousands of mutated messages: the adapter returns arrays consistent with the raw bytes
  or raises AdapterError; never another exception, never a view outside the buffer.
"""
import array
import functools
import struct
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.lib.array_utils import byte_bounds

import msg_adapters as ma
from msg_adapters import AdapterError

BASES = ["i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8"]
NAMES = ["x", "y", "z", "power", "doppler", "intensity", "v", "ring", "t", "label"]
STRUCT = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@functools.lru_cache(maxsize=None)
def flavour(name):
    return ma.rclpy_classes() if name == "rclpy" else ma.rosbags_classes()


def make_dtype(rng, names, order, float_names=()):
    """A structured dtype: random base types (float for ``float_names``) and counts, shuffled
    offsets with gaps, padded itemsize."""
    specs = [(n, str(rng.choice(["f4", "f8"])) if n in float_names else BASES[rng.integers(len(BASES))],
              int(rng.integers(1, 4))) for n in names]
    offsets, off = [0] * len(specs), 0
    for k in rng.permutation(len(specs)):
        off += int(rng.integers(0, 6))  # gap before the field (fields need not be aligned)
        offsets[k] = off
        off += np.dtype(specs[k][1]).itemsize * specs[k][2]
    formats = [order + b if c == 1 else (order + b, (c,)) for _, b, c in specs]
    return np.dtype({"names": [s[0] for s in specs], "formats": formats, "offsets": offsets,
                     "itemsize": off + int(rng.integers(0, 9))})


def random_points(rng, dtype, shape):
    """Points with every byte random (NaNs, denormals and padding garbage included)."""
    n = int(np.prod(shape))
    return rng.integers(0, 256, n * dtype.itemsize, dtype=np.uint8).view(dtype).reshape(shape)


@st.composite
def clouds(draw, require_xyz=False):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    names = draw(st.lists(st.sampled_from(NAMES), min_size=1, max_size=6, unique=True))
    if require_xyz:
        names = ["x", "y", "z"] + [n for n in names if n not in "xyz"]
    dtype = make_dtype(rng, names, draw(st.sampled_from("<>")))
    shape = (draw(st.integers(1, 4)), draw(st.integers(0, 6)))
    return rng, dtype, shape


def to_msg(points, flavour_name):
    """numpy -> PointCloud2 of the flavour; ``rosbags_cdr`` also serializes and deserializes."""
    c = flavour("rclpy" if flavour_name == "rclpy" else "rosbags")
    msg = ma.numpy_to_pointcloud2(points, c.header("radar", (3, 4)), classes=c)
    if flavour_name == "rosbags_cdr":
        raw = c.typestore.serialize_cdr(msg, msg.__msgtype__)
        msg = c.typestore.deserialize_cdr(raw, msg.__msgtype__)
    return msg


def big_endian(dtype):
    """Multi-byte fields are big-endian (1-byte types have no byte order)."""
    return any(dtype.fields[n][0].base.byteorder == ">" for n in dtype.names)


def same_fields(a, b):
    """Bytewise equality per field (NaN payloads included)."""
    assert a.dtype.names == b.dtype.names
    for name in a.dtype.names:
        assert a.dtype.fields[name][:2] == b.dtype.fields[name][:2], name
        assert a[name].tobytes() == b[name].tobytes(), name


@SETTINGS
@given(cloud=clouds(), flavour_name=st.sampled_from(["rclpy", "rosbags", "rosbags_cdr"]))
def test_round_trip_random_layouts(cloud, flavour_name):
    rng, dtype, shape = cloud
    points = random_points(rng, dtype, shape)
    msg = to_msg(points, flavour_name)
    assert (msg.height, msg.width) == (shape if shape[1] else (1, 0))
    assert bool(msg.is_bigendian) == big_endian(dtype)
    back = ma.read_points(msg, organized=True)
    assert back.shape == (shape if shape[1] else (1, 0))
    assert back.dtype.itemsize == dtype.itemsize
    same_fields(back.reshape(-1), points.reshape(-1))


@SETTINGS
@given(cloud=clouds(), flavour_name=st.sampled_from(["rclpy", "rosbags"]), pad=st.integers(1, 17))
def test_round_trip_row_padding(cloud, flavour_name, pad):
    rng, dtype, shape = cloud
    points = random_points(rng, dtype, shape)
    msg = to_msg(points, flavour_name)
    rows = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.row_step)
    padded = np.concatenate([rows, rng.integers(0, 256, (msg.height, pad), dtype=np.uint8)], axis=1)
    msg.row_step += pad
    msg.data = ma.fill_uint8(padded.reshape(-1), type(msg))
    back = ma.read_points(msg, organized=True)
    same_fields(back.reshape(-1), points.reshape(-1))


def reference_points(msg, name):
    """Raw bytes of field ``name`` for every point, read one by one: the ground truth."""
    f = next(f for f in msg.fields if str(f.name) == name)
    size = np.dtype(ma.DATATYPES[f.datatype]).itemsize * f.count
    data = bytes(msg.data)
    return b"".join(data[v * msg.row_step + u * msg.point_step + f.offset:][:size]
                    for v in range(msg.height) for u in range(msg.width))


def reference_features(msg, limits=ma.DEFAULT_LIMITS):
    """``([N, 5], non-finite rows, out-of-range rows)`` by ``struct.unpack_from`` per point, each
    value cast to float32 and each row checked against ``limits`` on its own."""
    order = ">" if msg.is_bigendian else "<"
    byname = {str(f.name): f for f in msg.fields if f.count > 0}  # count 0 occupies nothing
    used, _ = ma.resolve_feature_fields(list(byname))
    data, out, nonfinite, outside = bytes(msg.data), [], 0, 0
    lo, hi = limits.power_range
    with np.errstate(over="ignore", invalid="ignore"):
        for v in range(msg.height):
            for u in range(msg.width):
                base = v * msg.row_step + u * msg.point_step
                row = []
                for feat in ma.FEATURE_NAMES:
                    f = byname.get(used.get(feat))
                    row.append(np.float32(struct.unpack_from(order + STRUCT[f.datatype], data, base + f.offset)[0])
                               if f is not None else np.float32(0))
                x, y, z, power, doppler = row
                if not all(np.isfinite(row)):
                    nonfinite += 1
                elif x * x + y * y + z * z > limits.max_range_m ** 2 or not lo <= power <= hi \
                        or abs(doppler) > limits.doppler_abs_max:
                    outside += 1
                else:
                    out.append(row)
    return np.array(out, np.float32).reshape(-1, 5), nonfinite, outside


@SETTINGS
@given(cloud=clouds(require_xyz=True), flavour_name=st.sampled_from(["rclpy", "rosbags"]))
def test_features_match_struct_reference(cloud, flavour_name):
    rng, dtype, shape = cloud
    msg = to_msg(random_points(rng, dtype, shape), flavour_name)
    res = ma.pointcloud2_to_features(msg)
    ref, nonfinite, outside = reference_features(msg)
    assert res.features.dtype == np.float32 and res.features.shape == ref.shape
    np.testing.assert_array_equal(res.features, ref)
    assert (res.dropped_nonfinite, res.dropped_out_of_range) == (nonfinite, outside)


# ---- fuzz ------------------------------------------------------------------------------------

def _field(rng, msg):
    return msg.fields[int(rng.integers(len(msg.fields)))] if msg.fields else SimpleNamespace()


def _data_variant(rng, msg):
    raw = bytes(msg.data)
    return [raw, bytearray(raw), array.array("B", raw), np.frombuffer(raw, np.uint8).copy(),
            np.frombuffer(raw[: len(raw) // 4 * 4], np.float32).copy(), list(raw), list(raw) + [300], "abc",
            None, 12, np.zeros((2, 2), object)][int(rng.integers(11))]


MUTATIONS = {
    "datatype": lambda r, m: setattr(_field(r, m), "datatype", int(r.choice([-1, 0, 9, 255, r.integers(1, 9)]))),
    "offset": lambda r, m: setattr(_field(r, m), "offset",
                                   int(r.choice([-1, m.point_step - 1, m.point_step, 2**31, r.integers(0, 40)]))),
    "count": lambda r, m: setattr(_field(r, m), "count", int(r.choice([-1, 0, 2, 3, 2**20, 2**40]))),
    "name": lambda r, m: setattr(_field(r, m), "name", ["x", "", 123, m.fields[0].name if m.fields else "y",
                                                        "power"][int(r.integers(5))]),
    "drop_field": lambda r, m: m.fields.pop(int(r.integers(len(m.fields)))) if m.fields else None,
    "dup_field": lambda r, m: m.fields.append(SimpleNamespace(**vars(_field(r, m)))) if m.fields else None,
    "bad_fields": lambda r, m: setattr(m, "fields", [None, 5, [None], "xyz"][int(r.integers(4))]),
    "point_step": lambda r, m: setattr(m, "point_step", int(r.choice([0, 1, m.point_step - 1, m.point_step + 1,
                                                                       2**32 - 1, -1]))),
    "row_step": lambda r, m: setattr(m, "row_step", int(r.choice([0, m.row_step - 1, m.row_step + 3,
                                                                   2 * m.row_step, 2**40]))),
    "width": lambda r, m: setattr(m, "width", int(r.choice([0, m.width + 1, m.width - 1, 2**31, -1]))),
    "height": lambda r, m: setattr(m, "height", int(r.choice([0, m.height + 1, m.height - 1, 2**31, -1]))),
    "truncate": lambda r, m: setattr(m, "data", bytes(m.data)[: int(r.integers(0, len(m.data) + 1))]),
    "extend": lambda r, m: setattr(m, "data", bytes(m.data) + bytes(int(r.integers(1, 9)))),
    "data_type": lambda r, m: setattr(m, "data", _data_variant(r, m)),
    "endianness": lambda r, m: setattr(m, "is_bigendian", not m.is_bigendian),
    "no_header": lambda r, m: delattr(m, "header"),
    "no_attr": lambda r, m: delattr(m, ["data", "fields", "point_step", "width"][int(r.integers(4))]),
}


def base_message(rng):
    names = list(rng.choice(NAMES, size=int(rng.integers(1, 7)), replace=False))
    if rng.random() < 0.7:
        names = ["x", "y", "z"] + [n for n in names if n not in "xyz"]
    dtype = make_dtype(rng, names, "<" if rng.random() < 0.5 else ">")
    h, w = int(rng.integers(1, 4)), int(rng.integers(0, 6))
    pts = random_points(rng, dtype, (h, w))
    fields = ma.structured_to_fields(dtype, lambda **kw: SimpleNamespace(**kw))
    return SimpleNamespace(header=SimpleNamespace(frame_id="fuzz"), height=h, width=w, fields=fields,
                           is_bigendian=big_endian(dtype),
                           point_step=dtype.itemsize, row_step=dtype.itemsize * w, data=pts.tobytes(),
                           is_dense=False)


def check_decode(msg):
    """Either AdapterError, or arrays consistent with the message's bytes and inside its buffer."""
    try:
        pts = ma.read_points(msg)
    except AdapterError:
        pts = None
    if pts is not None:
        n = int(msg.height) * int(msg.width)
        assert isinstance(pts, np.ndarray) and pts.shape == (n,)
        if isinstance(msg.data, np.ndarray) and np.shares_memory(pts, msg.data):
            lo, hi = byte_bounds(pts)
            dlo, dhi = byte_bounds(msg.data)
            assert dlo <= lo and hi <= dhi, "view reaches outside the message buffer"
        if n:
            for name in pts.dtype.names or ():
                assert pts[name].tobytes() == reference_points(msg, name), name
    try:
        res = ma.pointcloud2_to_features(msg)
    except AdapterError:
        return pts is not None
    assert pts is not None, "features decoded a cloud that read_points refused"
    f = res.features
    assert f.dtype == np.float32 and f.ndim == 2 and f.shape[1] == 5 and np.isfinite(f).all()
    assert f.shape[0] + res.dropped_nonfinite + res.dropped_out_of_range == pts.shape[0]
    if f.shape[0]:
        np.testing.assert_array_equal(f, reference_features(msg)[0])
    return True


def test_fuzz_mutated_clouds():
    rng = np.random.default_rng(20261213)
    names = list(MUTATIONS)
    outcomes = {"decoded": 0, "refused": 0}
    for k in range(3000):
        msg = base_message(rng)
        applied = [names[int(i)] for i in rng.integers(len(names), size=int(rng.integers(0, 4)))]
        for name in applied:
            try:
                MUTATIONS[name](rng, msg)
            except (AttributeError, IndexError, TypeError, ValueError):
                pass  # the mutation itself did not apply (e.g. the field list is already gone)
        try:
            ok = check_decode(msg)
        except AdapterError:
            raise
        except AssertionError as exc:
            raise AssertionError(f"case {k}, mutations {applied}: {exc}") from exc
        except Exception as exc:  # anything but AdapterError is a bug in the adapter
            pytest.fail(f"case {k}, mutations {applied}: {type(exc).__name__}: {exc}")
        outcomes["decoded" if ok else "refused"] += 1
    # Both branches must be exercised in earnest, or the fuzz proves nothing.
    assert outcomes["decoded"] > 600 and outcomes["refused"] > 600, outcomes


# ---- structure classes: AdapterError, or finite features within the limits ----------------------
# Each class builds duck-typed clouds of one kind of damage; every case must either raise
# AdapterError or give float32 [N, 5] features that are finite, within the PointLimits, with every
# point accounted for (kept + non-finite + out of range), and no warning or stderr output. Some
# decoded clouds also go through the bundled model, as the adapter gives them and unfiltered.

UINT32_EDGES = [0, 1, 2**31 - 1, 2**31, 2**32 - 1, 2**32, 2**40, -1]
EXTREMES = [3e38, -3e38, 3.4028235e38, -3.4028235e38, np.inf, -np.inf, np.nan, 1e300, -1e300, 1e-45,
            1000.0, 1000.001, 200.0, -200.001, 1e4, -10001.0]
FEATURE_FIELDS = ["x", "y", "z", "power", "doppler"]


def layout_cloud(rng, names=None, order=None, height=None, width=None, float_features=False, row_pad=0):
    """A valid cloud (x y z first, random types, gaps and padding), every byte random;
    ``float_features``: the five features of a float type, so any float value can be written."""
    names = names or ["x", "y", "z"] + [n for n in rng.choice(NAMES, size=int(rng.integers(0, 5)), replace=False)
                                        if n not in "xyz"]
    dtype = make_dtype(rng, names, order or ("<" if rng.random() < 0.5 else ">"),
                       FEATURE_FIELDS if float_features else ())
    h = int(rng.integers(1, 4)) if height is None else height
    w = int(rng.integers(0, 7)) if width is None else width
    pts = random_points(rng, dtype, (h, w))
    fields = ma.structured_to_fields(dtype, lambda **kw: SimpleNamespace(**kw))
    rows = pts.view(np.uint8).reshape(h, w * dtype.itemsize)
    rows = np.concatenate([rows, rng.integers(0, 256, (h, row_pad), dtype=np.uint8)], axis=1)
    return SimpleNamespace(header=SimpleNamespace(frame_id="fuzz"), height=h, width=w, fields=fields,
                           is_bigendian=big_endian(dtype), point_step=dtype.itemsize,
                           row_step=dtype.itemsize * w + row_pad, data=rows.tobytes(), is_dense=False), pts


def in_grid_values(rng, pts):
    """Overwrite the features of ``pts`` with points inside the model's grid (float fields only)."""
    n = pts.shape
    lows_highs = {"x": (0, 51), "y": (-25, 25), "z": (-2, 4), "power": (0, 40), "doppler": (-20, 20)}
    for name, (lo, hi) in lows_highs.items():
        if name in pts.dtype.names and pts.dtype.fields[name][0].base.kind == "f":
            pts[name] = rng.uniform(lo, hi, n + pts.dtype.fields[name][0].shape)


def rebuild(msg, pts, row_pad=0):
    rows = pts.view(np.uint8).reshape(msg.height, -1)
    pad = np.zeros((msg.height, row_pad), np.uint8)
    msg.data = np.concatenate([rows, pad], axis=1).tobytes()
    msg.row_step = rows.shape[1] + row_pad


def class_random_fields(rng):
    """Fields with random names (x y z often, duplicates and empty names sometimes), types, offsets
    and counts; point_step, row_step and the data length near what they need."""
    names = list(rng.choice(NAMES + ["", "x", "power"], size=int(rng.integers(1, 9))))
    if rng.random() < 0.6:
        names = ["x", "y", "z"] + sorted(set(names) - {"x", "y", "z", ""})
    fields, off, end = [], 0, 0
    for n in names:
        dt = int(rng.integers(1, 9)) if rng.random() < 0.97 else int(rng.choice([0, 9, 255]))
        off = end + int(rng.integers(0, 3)) if rng.random() < 0.8 else int(rng.integers(0, 41))
        count = int(rng.choice([0, 1, 1, 1, 2, 3]))
        fields.append(SimpleNamespace(name=str(n), datatype=dt, offset=off, count=count))
        end = max(end, off + (ma.DATATYPES[dt].itemsize * count if dt in ma.DATATYPES else 1))
    h, w, ps = int(rng.integers(0, 4)), int(rng.integers(0, 7)), end + int(rng.integers(-1, 6))
    rs = w * ps + int(rng.integers(-1, 8))
    data = rng.integers(0, 256, max(0, h * rs + int(rng.integers(-1, 8))), dtype=np.uint8).tobytes()
    return SimpleNamespace(header=SimpleNamespace(frame_id="fuzz"), height=h, width=w, fields=fields,
                           is_bigendian=bool(rng.random() < 0.5), point_step=ps, row_step=rs, data=data)


def class_bad_offsets(rng):
    msg, _ = layout_cloud(rng)
    for f in rng.choice(msg.fields, size=int(rng.integers(1, 3))):
        other = msg.fields[int(rng.integers(len(msg.fields)))]
        f.offset = int(rng.choice([msg.point_step - 1, msg.point_step, msg.point_step + 3, other.offset + 1,
                                   *UINT32_EDGES]))
    return msg


def class_bad_steps(rng):
    msg, _ = layout_cloud(rng)
    ps, rs = msg.point_step, msg.row_step
    if rng.random() < 0.7:
        msg.point_step = int(rng.choice([ps - 1, ps + 1, 2 * ps, *UINT32_EDGES]))
    if rng.random() < 0.7:
        msg.row_step = int(rng.choice([rs - 1, rs + 1, 2 * rs, *UINT32_EDGES]))
    return msg


def class_row_step_data(rng):
    pad = int(rng.integers(0, 18))
    msg, pts = layout_cloud(rng, float_features=True)
    in_grid_values(rng, pts)
    rebuild(msg, pts, pad)
    raw = bytes(msg.data)
    cut = int(rng.choice([-msg.row_step, -1, 0, 0, 1, 7]))
    msg.data = raw[:max(0, len(raw) + cut)] if cut < 0 else raw + bytes(cut)
    if rng.random() < 0.3:
        msg.row_step = int(rng.integers(0, msg.width * msg.point_step + 1))  # at most one point's room short
    if rng.random() < 0.3:
        msg.data = [np.frombuffer(msg.data, np.uint8).copy(), bytearray(msg.data), array.array("B", msg.data),
                    memoryview(msg.data)][int(rng.integers(4))]
    return msg


def class_big_endian(rng):
    msg, pts = layout_cloud(rng, order=">", float_features=rng.random() < 0.5)
    if rng.random() < 0.5:
        in_grid_values(rng, pts)
        rebuild(msg, pts)
    if rng.random() < 0.3:
        msg.is_bigendian = not msg.is_bigendian  # the flag disagrees with the bytes
    return msg


def class_organized(rng):
    pad = int(rng.integers(0, 18))
    msg, pts = layout_cloud(rng, height=int(rng.integers(2, 9)), width=int(rng.integers(1, 9)),
                            float_features=True)
    in_grid_values(rng, pts)
    rebuild(msg, pts, pad)
    return msg


def class_extreme_values(rng):
    msg, pts = layout_cloud(rng, height=int(rng.integers(1, 3)), width=int(rng.integers(1, 40)),
                            float_features=True)
    in_grid_values(rng, pts)
    flat = pts.reshape(-1)
    with np.errstate(over="ignore"):  # 1e300 into a float32 field is inf: that is the point
        for _ in range(int(rng.integers(1, max(2, flat.size)))):
            name = str(rng.choice([n for n in FEATURE_FIELDS if n in pts.dtype.names]))
            k = int(rng.integers(flat.size))
            col = flat[name]
            value = EXTREMES[int(rng.integers(len(EXTREMES)))]
            if col.ndim > 1:
                col[k, 0] = value
            else:
                col[k] = value
    rebuild(msg, pts)
    return msg


def class_random_bytes(rng):
    msg, _ = layout_cloud(rng, height=int(rng.integers(1, 4)), width=int(rng.integers(1, 30)))
    msg.is_bigendian = bool(rng.random() < 0.5)
    return msg


def class_huge_counts(rng):
    msg, _ = layout_cloud(rng)
    f = msg.fields[int(rng.integers(len(msg.fields)))]
    f.count = int(rng.choice([2**16, 2**20, 2**28, 2**29, 2**31 - 1, 2**32 - 1, 2**40]))
    if rng.random() < 0.5:  # an empty cloud: only the field list can be wrong
        msg.width, msg.point_step, msg.row_step, msg.data = 0, 0, 0, b""
    return msg


def class_max_point_step(rng):
    msg, _ = layout_cloud(rng)
    msg.width = int(rng.choice([0, 1, 2, msg.width]))
    msg.point_step = 2**32 - 1
    msg.row_step = int(rng.choice([0, 2**32 - 1, msg.row_step]))
    return msg


STRUCTURE_CLASSES = {
    "random_fields": class_random_fields, "bad_offsets": class_bad_offsets, "bad_steps": class_bad_steps,
    "row_step_data": class_row_step_data, "big_endian": class_big_endian, "organized": class_organized,
    "extreme_values": class_extreme_values, "random_bytes": class_random_bytes,
    "huge_counts": class_huge_counts, "max_point_step": class_max_point_step,
}


def random_limits(rng):
    if rng.random() < 0.75:
        return None
    lo = float(rng.uniform(-100, 50))
    return ma.PointLimits(max_range_m=float(rng.uniform(1, 2000)), power_range=(lo, lo + float(rng.uniform(0, 100))),
                          doppler_abs_max=float(rng.uniform(0, 300)))


def check_features(msg, res, limits):
    """The decoded side of a case: finite, within the limits, every point accounted for."""
    limits = limits or ma.DEFAULT_LIMITS
    f = res.features
    assert f.dtype == np.float32 and f.ndim == 2 and f.shape[1] == 5
    assert np.isfinite(f).all(), "non-finite features"
    x, y, z, power, doppler = f.astype(np.float64).T
    assert (np.sqrt(x * x + y * y + z * z) <= limits.max_range_m * (1 + 1e-6)).all(), "beyond max_range_m"
    assert ((power >= limits.power_range[0]) & (power <= limits.power_range[1])).all(), "power outside its range"
    assert (np.abs(doppler) <= limits.doppler_abs_max).all(), "doppler beyond doppler_abs_max"
    assert f.shape[0] + res.dropped_nonfinite + res.dropped_out_of_range == int(msg.height) * int(msg.width)
    assert all(v.shape == (f.shape[0],) for v in res.extra.values())


def unfiltered_features(msg):
    """[N, 5] float32 straight from the cloud's fields, no row dropped: what a caller that skips
    the adapter would hand the predictor."""
    pts = ma.read_points(msg)
    used, _ = ma.resolve_feature_fields(pts.dtype.names)
    out = np.zeros((pts.shape[0], 5), np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        for col, feat in enumerate(ma.FEATURE_NAMES):
            if feat in used:
                src = pts[used[feat]]
                out[:, col] = src[:, 0] if src.ndim > 1 else src
    return out


def run_structure_fuzz(cases, predict_cases, seed, predictor):
    """``cases`` clouds spread over the classes; ``predict_cases`` decoded non-empty ones also go
    through ``predictor``, with the adapter's features and unfiltered. Returns the tally."""
    rng = np.random.default_rng(seed)
    names = list(STRUCTURE_CLASSES)
    tally = {"cases": 0, "decoded": 0, "refused": 0, "other_exceptions": [], "bad_features": [],
             "out_of_range_rows": 0, "predicted": 0, "nonfinite_predictions": 0}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a numpy warning is a failure, not noise on stderr
        for k in range(cases):
            cls = names[k % len(names)]
            limits = random_limits(rng)
            try:
                msg = STRUCTURE_CLASSES[cls](rng)
                res = ma.pointcloud2_to_features(msg, extra=("label", "ring") if k % 3 == 0 else (), limits=limits)
            except AdapterError:
                tally["refused"] += 1
                continue
            except Exception as exc:  # anything but AdapterError is a bug in the adapter
                tally["other_exceptions"].append(f"case {k} ({cls}): {type(exc).__name__}: {exc}")
                continue
            finally:
                tally["cases"] += 1
            tally["decoded"] += 1
            tally["out_of_range_rows"] += res.dropped_out_of_range
            try:
                check_features(msg, res, limits)
            except AssertionError as exc:
                tally["bad_features"].append(f"case {k} ({cls}): {exc}")
            if tally["predicted"] < predict_cases and res.features.shape[0] and cls in ("extreme_values", "organized",
                                                                                       "big_endian"):
                tally["predicted"] += 1
                for points in (res.features, unfiltered_features(msg)):
                    out = predictor.predict(points)
                    if not (np.isfinite(out.occupancy).all() and np.isfinite(out.height_map).all()):
                        tally["nonfinite_predictions"] += 1
    return tally


@pytest.fixture(scope="module")
def predictor():
    from rolls_core.inference import Predictor
    return Predictor.from_checkpoint(None, threads=1)


def assert_clean(tally, capfd, cases, predict_cases):
    assert tally["other_exceptions"] == [] and tally["bad_features"] == [], tally
    assert tally["nonfinite_predictions"] == 0, tally
    assert capfd.readouterr().err == ""
    # Both outcomes in earnest, out-of-range rows seen and the predictor reached, or the fuzz proves nothing.
    assert tally["cases"] == cases and tally["decoded"] > cases // 4 and tally["refused"] > cases // 4, tally
    assert tally["out_of_range_rows"] > cases and tally["predicted"] == predict_cases, tally


def test_fuzz_structure_classes(predictor, capfd):
    tally = run_structure_fuzz(400, 40, seed=7, predictor=predictor)
    assert_clean(tally, capfd, 400, 40)


@pytest.mark.slow
def test_fuzz_structure_classes_many(predictor, capfd):
    tally = run_structure_fuzz(12000, 400, seed=11, predictor=predictor)
    with capfd.disabled():
        print(f"\nstructure fuzz: {tally['cases']} cases, {tally['decoded']} decoded, {tally['refused']} refused, "
              f"{len(tally['other_exceptions'])} other exceptions, {len(tally['bad_features'])} bad feature arrays, "
              f"{tally['predicted']} through the predictor, {tally['nonfinite_predictions']} non-finite predictions")
    assert_clean(tally, capfd, 12000, 400)


# ---- grid and image entry points on bad input -----------------------------------------------

BAD_NUMBERS = [0, 1, 3, -1, 2**31, 2**32 - 1, 2**40, 2**63, 10**400, 1.5, float("nan"), float("inf"), "a", None]


def grid_spec(lower, voxel, bev):
    return SimpleNamespace(lower=lower, voxel=voxel, bev_shape=bev)


def test_fuzz_grid_and_image_entry_points(capfd):
    """Builders and decoders of OccupancyGrid and Image given random bad arrays, specs,
    numbers and messages (each argument good or bad at random): a message, an array, or
    AdapterError; no warning."""
    c = ma.rosbags_classes()
    hdr = c.header("grid", (1, 2))
    arrays = [np.zeros(3, np.int8), np.zeros((3, 4), np.float32), np.full((3, 4), 101), np.zeros((3, 4), bool),
              np.zeros((3, 4), np.uint64) + 2**63, np.array([[None]]), [[1, 2], [3, "a"]], np.zeros((0, 4), np.int8),
              np.zeros((3, 4), np.complex64), "abc", None, 5, np.zeros((3, 4, 3), np.uint8),
              np.zeros((3, 4, 2), np.uint8), np.full((3, 4), np.nan, np.float32), np.full((3, 4), 1e300),
              np.zeros((3, 4), np.int64) + 2**62, np.zeros((3, 4), ">f4"), np.zeros((3, 4), "U2"),
              np.zeros((3, 4), "M8[s]")]
    specs = [5, grid_spec((np.nan, 0), (0.4, 0.4), (3, 4)), grid_spec((0, 0), (0, 0), (3, 4)),
             grid_spec((0, 0), (np.inf, np.inf), (3, 4)), grid_spec((0, 0), (0.4, 0.4), (float("inf"), 4)),
             grid_spec((0, 0), (0.4, 0.4), None), grid_spec("ab", (0.4, 0.4), (3, 4)),
             grid_spec((0, 0), (0.4,), (3, 4)), grid_spec((0, 0), (0.4, 0.5), (3, 4)),
             grid_spec((10**400, 0), (0.4, 0.4), (3, 4)), grid_spec(([1], [2]), (0.4, 0.4), (3, 4))]
    origins = [None, (0,), (np.nan, 0), (10**400, 0), "ab", 5, (1, 2, 3, 4), ("a", 1)]
    data = [bytes(11), None, "abc", np.zeros((3, 4), np.float32), [300] * 12, bytes(3)]
    rng = np.random.default_rng(17)

    def arg(good, bad):
        return good if rng.random() < 0.6 else bad[int(rng.integers(len(bad)))]

    def place():
        return SimpleNamespace(position=SimpleNamespace(x=0.0, y=0.0, z=0.0),
                               orientation=SimpleNamespace(x=0.0, y=0.0, z=0.0, w=1.0))

    calls = [
        lambda: ma.numpy_to_occupancy_grid(arg(np.zeros((3, 4), np.int8), arrays),
                                           arg(grid_spec((0, 0), (0.4, 0.4), (3, 4)), specs), hdr, c),
        lambda: ma.numpy_to_occupancy_grid(arg(np.zeros((3, 4), np.int8), arrays), None, hdr, c,
                                           resolution=arg(0.4, BAD_NUMBERS), origin=arg((0, 0, 0), origins)),
        lambda: ma.numpy_to_image(arg(np.zeros((3, 4), np.float32), arrays), arg("32FC1", ["bad", None, "rgb8"]),
                                  hdr, c, layout=arg("grid", ["image", "x"])),
        lambda: ma.occupancy_grid_to_numpy(SimpleNamespace(header=hdr, data=arg(bytes(12), data), info=SimpleNamespace(
            width=arg(4, BAD_NUMBERS), height=arg(3, BAD_NUMBERS), resolution=arg(0.4, BAD_NUMBERS), origin=place()))),
        lambda: ma.image_to_numpy(SimpleNamespace(
            header=hdr, encoding=arg("mono8", ["bad", None, "32FC1", "rgb8"]), height=arg(3, BAD_NUMBERS),
            width=arg(4, BAD_NUMBERS), step=arg(4, BAD_NUMBERS), is_bigendian=bool(rng.random() < 0.5),
            data=arg(bytes(12), data)), layout=arg("grid", ["image", "x"])),
    ]
    made = refused = 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for k in range(2000):
            try:
                calls[k % len(calls)]()
                made += 1
            except AdapterError:
                refused += 1
    assert capfd.readouterr().err == ""
    assert made > 400 and refused > 400, (made, refused)
