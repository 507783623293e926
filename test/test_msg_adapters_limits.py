"""PointLimits: rows outside the physical ranges are dropped and counted, on numbers checked by hand;
clouds whose layout numpy cannot describe are refused; the Predictor drops the same rows itself."""
import struct
import warnings
from types import SimpleNamespace

import numpy as np
import pytest

import msg_adapters as ma
from msg_adapters import AdapterError, PointLimits
from rolls_core.inference import Predictor

SIM = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("power", 12, 7, 1), ("doppler", 16, 7, 1),
       ("label", 20, 6, 1)]


def sim_cloud(rows, fields=SIM):
    """Duck-typed PointCloud2: x y z power doppler float32 + a uint32 label, point_step 24."""
    data = b"".join(struct.pack("<5fI", *r, k) for k, r in enumerate(rows))
    return SimpleNamespace(header=SimpleNamespace(frame_id="radar"), height=1, width=len(rows), is_bigendian=False,
                           point_step=24, row_step=24 * len(rows), data=data, is_dense=False,
                           fields=[SimpleNamespace(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields])


nan = float("nan")
ROWS = [
    (600, 800, 0, 10, 5),      # 0 kept: range exactly 1000 m (bounds are inclusive)
    (600, 800, 1, 10, 5),      # 1 out of range: 1000.0005 m
    (1, 2, 3, 1e4, -200),      # 2 kept: power and |Doppler| at their bounds
    (1, 2, 3, 10001, 0),       # 3 out of range: power
    (1, 2, 3, 0, 200.5),       # 4 out of range: Doppler
    (1, 2, 3, 3e38, -3e38),    # 5 out of range: power and Doppler near float32's largest
    (3e38, 3e38, 3e38, 0, 0),  # 6 out of range: the squared range overflows float32
    (nan, 2, 3, 0, 0),         # 7 non-finite
]


@pytest.mark.filterwarnings("error")  # no overflow warning from the 3e38 rows
def test_rows_beyond_the_default_limits_are_dropped_and_counted():
    res = ma.pointcloud2_to_features(sim_cloud(ROWS), extra=("label",))
    assert res.features.tolist() == [[600, 800, 0, 10, 5], [1, 2, 3, 1e4, -200]]
    assert (res.dropped_nonfinite, res.dropped_out_of_range) == (1, 5)
    assert res.extra["label"].tolist() == [0, 2]  # extra fields stay row-aligned


def test_explicit_limits_and_mask_origin():
    limits = PointLimits(max_range_m=10, power_range=(0, 50), doppler_abs_max=5)
    rows = [(6, 8, 0, 50, -5), (6, 8, 0.1, 1, 1), (1, 1, 1, -0.5, 0), (1, 1, 1, 1, 5.5)]
    res = ma.pointcloud2_to_features(sim_cloud(rows), limits=limits)
    assert res.features.tolist() == [[6, 8, 0, 50, -5]] and res.dropped_out_of_range == 3
    pts = np.array([[16, 8, 0, 0, 0], [6, 8, 0, 0, 0]], np.float32)  # 10 m and 4 m from a sensor at x = 10
    assert limits.mask(pts, origin=(10, 0, 0)).tolist() == [True, True]
    assert limits.mask(pts).tolist() == [False, True]


def test_mask_shortcut_and_row_check_agree():
    """Values all inside one box within every limit take the two-reduction shortcut; one value
    outside the box sends the cloud through the row check, which must keep the same rows."""
    limits = PointLimits(max_range_m=100, power_range=(-50, 50), doppler_abs_max=40)
    rng = np.random.default_rng(5)
    inside = rng.uniform(-23, 23, (1000, 5)).astype(np.float32)  # 3 * 23**2 < 100**2, |v| <= 40, -50 <= v <= 50
    assert limits.mask(inside).all() and limits.mask(inside, origin=(0, 0, 10)).all()
    edge = np.array([[60, 80, 0, -50, 40], [60, 80, 0.1, 0, 0], [0, 0, 0, 50.01, 0]], np.float32)
    assert limits.mask(np.concatenate([inside, edge])).tolist() == [True] * 1000 + [True, False, False]
    assert limits.mask(inside, origin=(0, 0, 90)).tolist() == (np.linalg.norm(
        inside[:, :3].astype(np.float64) - (0, 0, 90), axis=1) <= 100).tolist()
    assert limits.mask(np.zeros((0, 5), np.float32)).shape == (0,)


@pytest.mark.parametrize("kwargs", [dict(max_range_m=0), dict(max_range_m=nan), dict(max_range_m=1e19),
                                    dict(doppler_abs_max=-1),
                                    dict(power_range=(5, 1)), dict(power_range=(0, float("inf"))),
                                    dict(doppler_abs_max=1e300), dict(power_range=(nan, 1)),
                                    dict(power_range=3), dict(max_range_m="far")])
def test_bad_limits_are_refused(kwargs):
    with pytest.raises(AdapterError, match="PointLimits"):
        PointLimits(**kwargs)


def test_limits_must_be_point_limits():
    with pytest.raises(AdapterError, match="limits must be a msg_adapters.PointLimits"):
        ma.pointcloud2_to_features(sim_cloud(ROWS[:1]), limits={"max_range_m": 10})


def layout(width, fields, point_step, data=b""):
    return SimpleNamespace(header=SimpleNamespace(frame_id="radar"), height=1, width=width, is_bigendian=False,
                           point_step=point_step, row_step=point_step * width, data=data,
                           fields=[SimpleNamespace(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields])


XYZ = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)]


@pytest.mark.parametrize("msg, problem", [
    # an empty cloud whose x field claims 2**31 - 1 floats: 8 GiB per point
    (layout(0, [("x", 0, 7, 2**31 - 1)] + XYZ[1:], 0), "field 'x' .offset 0, count 2147483647, 8589934588 bytes."),
    (layout(0, [("x", 0, 8, 2**28)] + XYZ[1:], 0), "field 'x' .offset 0, count 268435456, 2147483648 bytes."),
    (layout(1, XYZ, 2**32 - 1, bytes(12)), "point_step 4294967295 is larger than the largest point"),
    (layout(1, XYZ, 2**32, bytes(12)), "point_step must be uint32|must be uint32"),
    (layout(2**32, XYZ, 12), "must be uint32"),
])
def test_layouts_numpy_cannot_describe_are_refused(msg, problem):
    with pytest.raises(AdapterError, match=problem):
        ma.pointcloud2_to_features(msg)


def test_grid_and_image_builders_refuse_overflowing_numbers():
    c = ma.rosbags_classes()
    hdr = c.header("grid", (1, 2))
    with pytest.raises(AdapterError, match="resolution must be a number"):
        ma.numpy_to_occupancy_grid(np.zeros((2, 2), np.int8), None, hdr, c, resolution=10**400, origin=(0, 0))
    spec = SimpleNamespace(lower=(0, 0), voxel=(0.4, 0.4), bev_shape=(float("inf"), 2))
    with pytest.raises(AdapterError, match="spec must have lower, voxel and bev_shape"):
        ma.numpy_to_occupancy_grid(np.zeros((2, 2), np.int8), spec, hdr, c)
    with pytest.raises(AdapterError, match="values do not fit float32"):
        ma.numpy_to_image(np.full((2, 2), 1e300), "32FC1", hdr, c)
    empty = SimpleNamespace(header=hdr, encoding="mono8", height=0, width=2**62, step=0, is_bigendian=0, data=b"")
    with pytest.raises(AdapterError, match="must be uint32"):
        ma.image_to_numpy(empty)


@pytest.fixture(scope="module")
def predictor():
    return Predictor.from_checkpoint(None, threads=1)


def test_predictor_drops_rows_beyond_the_limits_itself(predictor):
    """A caller that skips the adapter: rows of +-3e38, NaN, power 2e4 or 1.5 km away change nothing."""
    rng = np.random.default_rng(3)
    good = np.c_[rng.uniform(2, 40, (60, 1)), rng.uniform(-20, 20, (60, 1)), rng.uniform(-1, 2, (60, 1)),
                 rng.uniform(0, 30, (60, 1)), rng.uniform(-10, 10, (60, 1))].astype(np.float32)
    bad = good[:5].copy()  # inside the grid, so only the limits can drop them
    bad[0, 3], bad[1, 4], bad[2, 3:] = 3e38, -3e38, (3e38, -3e38)
    bad[3, 3], bad[4, 2] = 2e4, nan
    far = good[:1].copy()
    far[0, 0] = 1500.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ref = predictor.predict(good)
        out = predictor.predict(np.concatenate([bad[:3], good, far, bad[3:]]).astype(np.float64))
    np.testing.assert_array_equal(out.occupancy, ref.occupancy)
    np.testing.assert_array_equal(out.height_map, ref.height_map)
    assert np.isfinite(out.occupancy).all() and np.isfinite(out.height_map).all()
