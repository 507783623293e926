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


def make_dtype(rng, names, order):
    """A structured dtype: random base types and counts, shuffled offsets with gaps, padded itemsize."""
    specs = [(n, BASES[rng.integers(len(BASES))], int(rng.integers(1, 4))) for n in names]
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
