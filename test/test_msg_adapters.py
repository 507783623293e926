"""msg_adapters on clouds, grids and images whose bytes and numbers can be checked by hand.

Vendor clouds are packed here with ``struct`` (not with our encoder), field for field as
the drivers publish them, so decoding is checked against an independent writer.
"""
import array
import struct
from types import SimpleNamespace

import numpy as np
import pytest

import msg_adapters as ma
from msg_adapters import AdapterError
from rolls_core.grid import GridSpec

F32, I8 = 7, 1
FLAVOURS = ["rclpy", "rosbags"]


@pytest.fixture(scope="module", params=FLAVOURS)
def classes(request):
    return ma.rclpy_classes() if request.param == "rclpy" else ma.rosbags_classes()


def cloud(classes, fields, point_step, rows, frame_id="radar", width=None, height=1, row_step=None,
          bigendian=False):
    """A PointCloud2 of ``classes``' flavour from (name, offset, datatype, count) fields and
    raw point bytes ``rows`` (one bytes object per point, each ``point_step`` long)."""
    data = b"".join(rows)
    width = len(rows) // height if width is None else width
    pf = [classes.PointField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields]
    return classes.PointCloud2(header=classes.header(frame_id, (5, 6)), height=height, width=width, fields=pf,
                               is_bigendian=bigendian, point_step=point_step,
                               row_step=point_step * width if row_step is None else row_step,
                               data=ma.fill_uint8(np.frombuffer(data, np.uint8), classes.PointCloud2), is_dense=True)


# ---- vendor clouds ---------------------------------------------------------------------------

def ti_mmwave_cloud(classes, points):
    """TI mmWave driver (ti_mmwave_rospkg): PCL PointXYZIV, x y z _ intensity velocity _ _,
    point_step 32 (EIGEN_ALIGN16 padding), empty frame_id."""
    fields = [("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1), ("intensity", 16, F32, 1),
              ("velocity", 20, F32, 1)]
    rows = [struct.pack("<fff4xff8x", *p) for p in points]
    return cloud(classes, fields, 32, rows, frame_id="")


def oculii_eagle_cloud(classes, points):
    """Oculii Eagle (e.g. MSC-RAD4R /oculii_radar/point_cloud): x y z Doppler Range Power Alpha Beta."""
    names = ["x", "y", "z", "Doppler", "Range", "Power", "Alpha", "Beta"]
    fields = [(n, 4 * k, F32, 1) for k, n in enumerate(names)]
    return cloud(classes, fields, 32, [struct.pack("<8f", *p) for p in points], frame_id="oculii")


def ars548_cloud(classes, points):
    """Continental ARS548 (ars548_ros detection cloud): setPointCloud2Fields packs fields back
    to back, so azimuth and elevation sit at the unaligned offsets 21 and 25, point_step 29."""
    fields = [("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1), ("v", 12, F32, 1), ("r", 16, F32, 1),
              ("RCS", 20, I8, 1), ("azimuth", 21, F32, 1), ("elevation", 25, F32, 1)]
    return cloud(classes, fields, 29, [struct.pack("<5fbff", *p) for p in points], frame_id="ars548")


def test_ti_mmwave_cloud(classes):
    msg = ti_mmwave_cloud(classes, [(1.0, 2.0, 0.5, 17.5, -3.25), (4.0, -1.0, 0.0, 9.0, 0.75)])
    res = ma.pointcloud2_to_features(msg)
    np.testing.assert_array_equal(res.features, [[1.0, 2.0, 0.5, 17.5, -3.25], [4.0, -1.0, 0.0, 9.0, 0.75]])
    assert res.source_fields == {"x": "x", "y": "y", "z": "z", "power": "intensity", "doppler": "velocity"}
    assert res.missing == () and res.dropped_nonfinite == 0
    assert ma.read_points(msg).dtype.itemsize == 32


def test_oculii_eagle_cloud(classes):
    # Range (20.0) and Alpha/Beta must not be mistaken for power or doppler.
    msg = oculii_eagle_cloud(classes, [(10.0, 1.0, 0.5, -2.5, 20.0, 33.0, 0.1, 0.05)])
    res = ma.pointcloud2_to_features(msg)
    np.testing.assert_array_equal(res.features, [[10.0, 1.0, 0.5, 33.0, -2.5]])
    assert res.source_fields["power"] == "Power" and res.source_fields["doppler"] == "Doppler"


def test_ars548_cloud(classes):
    # RCS is int8 dBsm and may be negative; doppler is the radial velocity 'v'; 'r' is range.
    msg = ars548_cloud(classes, [(12.0, -0.5, 0.25, -4.5, 12.02, -12, 0.04, 0.02),
                                 (30.0, 3.0, 1.0, 1.5, 30.16, 25, 0.1, 0.03)])
    res = ma.pointcloud2_to_features(msg)
    np.testing.assert_array_equal(res.features, [[12.0, -0.5, 0.25, -12.0, -4.5], [30.0, 3.0, 1.0, 25.0, 1.5]])
    assert res.source_fields["power"] == "RCS" and res.source_fields["doppler"] == "v"
    pts = ma.read_points(msg)
    assert pts.dtype.itemsize == 29 and pts.dtype.fields["azimuth"][1] == 21
    np.testing.assert_allclose(pts["elevation"], [0.02, 0.03], rtol=1e-7)


def test_error_names_empty_frame_id(classes):
    msg = ti_mmwave_cloud(classes, [(1, 2, 3, 4, 5)])
    msg.fields = msg.fields[1:]  # drop x
    with pytest.raises(AdapterError, match=r"PointCloud2\(frame_id=''\): required field 'x' is missing"):
        ma.pointcloud2_to_features(msg)


# ---- layouts ---------------------------------------------------------------------------------

ALL_TYPES = [  # (datatype, struct char, extreme value)
    (1, "b", -128), (2, "B", 255), (3, "h", -32768), (4, "H", 65535), (5, "i", -2**31), (6, "I", 2**32 - 1),
    (7, "f", 1.5), (8, "d", -2.25)]


@pytest.mark.parametrize("bigendian", [False, True])
def test_all_eight_datatypes(classes, bigendian):
    order = ">" if bigendian else "<"
    fields, fmt, off = [], order, 0
    for k, (dt, ch, _) in enumerate(ALL_TYPES):
        fields.append((f"f{k}", off, dt, 1))
        fmt += ch
        off += struct.calcsize(order + ch)
    row = struct.pack(fmt, *[v for _, _, v in ALL_TYPES])
    msg = cloud(classes, fields, len(row), [row, row], bigendian=bigendian)
    pts = ma.read_points(msg)
    assert pts.dtype.itemsize == 1 + 1 + 2 + 2 + 4 + 4 + 4 + 8
    for k, (_, _, v) in enumerate(ALL_TYPES):
        assert pts[f"f{k}"].tolist() == [v, v]


def test_count_point_step_padding_and_first_element():
    c = ma.rclpy_classes()
    # x y z as one float32[3] field would not be found; here 'power' has count 2 (two receive channels).
    fields = [("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1), ("power", 12, F32, 2)]
    rows = [struct.pack("<5f12x", 1, 2, 3, 40.0, 41.0), struct.pack("<5f12x", 4, 5, 6, 50.0, 51.0)]
    msg = cloud(c, fields, 32, rows)
    pts = ma.read_points(msg)
    assert pts["power"].shape == (2, 2) and pts["power"].tolist() == [[40, 41], [50, 51]]
    res = ma.pointcloud2_to_features(msg)
    np.testing.assert_array_equal(res.features, [[1, 2, 3, 40, 0], [4, 5, 6, 50, 0]])
    assert res.missing == ("doppler",)


def test_organized_cloud_with_row_padding(classes):
    # 2 rows x 3 points of 12 bytes, each row padded to 40 bytes (4 bytes of 0xEE).
    fields = [("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1)]
    data = b""
    for v in range(2):
        data += b"".join(struct.pack("<3f", 10 * v + u, v, u) for u in range(3)) + b"\xee" * 4
    msg = cloud(classes, fields, 12, [data], width=3, height=2, row_step=40)
    grid = ma.read_points(msg, organized=True)
    assert grid.shape == (2, 3)
    assert grid["x"].tolist() == [[0, 1, 2], [10, 11, 12]]
    flat = ma.pointcloud2_to_features(msg).features
    assert flat[:, 0].tolist() == [0, 1, 2, 10, 11, 12] and flat[:, 1].tolist() == [0, 0, 0, 1, 1, 1]


def test_zero_copy_view_of_rosbags_data():
    c = ma.rosbags_classes()
    msg = ti_mmwave_cloud(c, [(1, 2, 3, 4, 5)] * 4)
    msg.data = msg.data.copy()  # writable, as after deserialize_cdr
    pts = ma.read_points(msg)
    assert np.shares_memory(pts, msg.data)
    msg.data[0:4] = np.frombuffer(struct.pack("<f", 9.0), np.uint8)
    assert pts["x"][0] == 9.0  # a view, not a copy


def test_empty_clouds(classes):
    msg = ti_mmwave_cloud(classes, [])
    assert ma.read_points(msg).shape == (0,)
    res = ma.pointcloud2_to_features(msg)
    assert res.features.shape == (0, 5) and res.features.dtype == np.float32
    # A default-constructed message (no fields, point_step 0) is an empty cloud, not an error.
    blank = classes.PointCloud2(header=classes.header("r"), height=1, width=0, fields=[], is_bigendian=False,
                                point_step=0, row_step=0, data=ma.fill_uint8(np.zeros(0, np.uint8),
                                                                             classes.PointCloud2), is_dense=True)
    assert ma.pointcloud2_to_features(blank).features.shape == (0, 5)
    # An empty cloud that has fields is still checked for x, y, z.
    with pytest.raises(AdapterError, match="required field 'y' is missing"):
        ma.pointcloud2_to_features(ma.numpy_to_pointcloud2(np.zeros(0, [("x", "<f4")]), classes.header("r"),
                                                           classes=classes))


def test_nonfinite_rows_dropped_and_counted(classes):
    nan, inf = float("nan"), float("inf")
    msg = ti_mmwave_cloud(classes, [(1, 1, 1, 1, 1), (nan, 2, 2, 2, 2), (3, 3, 3, 3, -inf), (4, 4, 4, 4, 4)])
    res = ma.pointcloud2_to_features(msg)
    assert res.dropped_nonfinite == 2
    assert res.features[:, 0].tolist() == [1.0, 4.0]


def test_float64_beyond_float32_is_dropped_not_an_error():
    c = ma.rclpy_classes()
    rows = [struct.pack("<3d", 1e300, 0, 0), struct.pack("<3d", 1.0, 2.0, 3.0)]
    msg = cloud(c, [("x", 0, 8, 1), ("y", 8, 8, 1), ("z", 16, 8, 1)], 24, rows)
    res = ma.pointcloud2_to_features(msg)
    assert res.features.tolist() == [[1, 2, 3, 0, 0]] and res.dropped_nonfinite == 1
    assert res.missing == ("power", "doppler")


def test_alias_override():
    c = ma.rclpy_classes()
    msg = ti_mmwave_cloud(c, [(1, 2, 3, 4, 5)])
    res = ma.pointcloud2_to_features(msg, aliases={"power": ("velocity",), "doppler": ("nothing",)})
    assert res.features.tolist() == [[1, 2, 3, 5, 0]] and res.missing == ("doppler",)


XYZ = [("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1)]


@pytest.mark.parametrize("mutate, problem", [
    (lambda m: setattr(m, "fields", m.fields[:2]), "required field 'z' is missing"),
    (lambda m: setattr(m, "point_step", 8), "field 'z' .offset 8, 4 bytes. does not fit point_step 8"),
    (lambda m: setattr(m, "data", m.data[:-1]), "data has 23 bytes, height 1 \\* row_step 24 needs 24"),
    (lambda m: setattr(m.fields[1], "datatype", 9), "field 'y' has unknown datatype 9"),
    (lambda m: setattr(m.fields[1], "datatype", 0), "field 'y' has unknown datatype 0"),
    (lambda m: setattr(m.fields[2], "name", "x"), "duplicate field name 'x'"),
    (lambda m: setattr(m.fields[1], "offset", 2), "fields 'x' and 'y' overlap"),
    (lambda m: setattr(m.fields[0], "name", ""), "a field has an empty name"),
    (lambda m: setattr(m, "row_step", 20), "row_step 20 < width 2 \\* point_step 12"),
    (lambda m: setattr(m, "point_step", 0), "point_step is 0 for a non-empty cloud"),
    (lambda m: setattr(m, "data", "abc"), "data is not a byte buffer"),
    (lambda m: setattr(m, "data", [1, 2, 300]), "data is not a byte buffer"),
    (lambda m: setattr(m, "fields", None), "not a PointCloud2"),
    (lambda m: setattr(m, "fields", [object()]), "a field is not a PointField"),
    (lambda m: delattr(m, "height"), "not a PointCloud2"),
])
def test_malformed_clouds_raise_adapter_error(mutate, problem):
    # Duck-typed message so that any field can be broken (rclpy's setters reject some of these).
    msg = SimpleNamespace(
        header=SimpleNamespace(frame_id="radar"), height=1, width=2, is_bigendian=False, point_step=12,
        row_step=24, fields=[SimpleNamespace(name=n, offset=o, datatype=d, count=c) for n, o, d, c in XYZ],
        data=struct.pack("<6f", *range(6)), is_dense=True)
    mutate(msg)
    with pytest.raises(AdapterError, match=problem):
        ma.pointcloud2_to_features(msg)


def test_numpy_to_pointcloud2_rejects_what_pointfield_cannot_say(classes):
    hdr = classes.header("r")
    with pytest.raises(AdapterError, match="expected a structured array"):
        ma.numpy_to_pointcloud2(np.zeros((3, 3), np.float32), hdr, classes=classes)
    with pytest.raises(AdapterError, match="field 'ok' has type bool"):
        ma.numpy_to_pointcloud2(np.zeros(3, [("x", "<f4"), ("ok", "?")]), hdr, classes=classes)
    with pytest.raises(AdapterError, match="field 't' has type int64"):
        ma.numpy_to_pointcloud2(np.zeros(3, [("x", "<f4"), ("t", "<i8")]), hdr, classes=classes)
    with pytest.raises(AdapterError, match="mix little- and big-endian"):
        ma.numpy_to_pointcloud2(np.zeros(3, [("x", "<f4"), ("y", ">f4")]), hdr, classes=classes)
    with pytest.raises(AdapterError, match="5 points do not split into 2 rows"):
        ma.numpy_to_pointcloud2(np.zeros(5, [("x", "<f4")]), hdr, classes=classes, height=2)


def test_builder_fills_data_in_bulk(classes):
    msg = ma.numpy_to_pointcloud2(np.zeros(4, [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]),
                                  classes.header("r"), classes=classes)
    want = array.array if classes.data_as == "array" else np.ndarray
    assert isinstance(msg.data, want) and len(msg.data) == 48
    assert (msg.width, msg.height, msg.point_step, msg.row_step) == (4, 1, 12, 48)


# ---- OccupancyGrid ---------------------------------------------------------------------------

def test_occupancy_grid_paper_geometry_by_hand(classes):
    spec = GridSpec()  # x [0, 51.2), y [-25.6, 25.6), 0.4 m: 128 x 128
    # (10.2 - 0) / 0.4 = 25.5 -> i = 25; (-3.0 + 25.6) / 0.4 = 56.5 -> j = 56; data index 56 * 128 + 25
    i, j = spec.point_to_cell(np.array([[10.2, -3.0, 0.0]]))[0]
    assert (i, j) == (25, 56)
    grid = np.zeros(spec.bev_shape, np.int8)
    grid[i, j] = 100
    grid[0, 0] = -1
    msg = ma.numpy_to_occupancy_grid(grid, spec, classes.header("lidar", (12, 500)), classes)
    assert (msg.info.width, msg.info.height) == (128, 128)
    assert msg.info.resolution == pytest.approx(0.4)
    p = msg.info.origin.position
    assert (p.x, p.y, p.z) == (0.0, pytest.approx(-25.6), 0.0)
    assert msg.info.origin.orientation.w == 1.0
    assert msg.header.frame_id == "lidar" and (msg.info.map_load_time.sec, msg.info.map_load_time.nanosec) == (12, 500)
    data = np.asarray(msg.data, dtype=np.int8)
    assert data[7193] == 100 and 56 * 128 + 25 == 7193
    assert data[0] == -1 and np.count_nonzero(data) == 2
    # The corner of cell (25, 56) is origin + (25, 56) * 0.4 = (10.0, -3.2): the point is inside it.
    assert p.x + 25 * 0.4 <= 10.2 < p.x + 26 * 0.4 and p.y + 56 * 0.4 <= -3.0 < p.y + 57 * 0.4
    back = ma.occupancy_grid_to_numpy(msg)
    np.testing.assert_array_equal(back.grid, grid)
    assert back.frame_id == "lidar" and back.stamp == (12, 500)


def test_occupancy_grid_non_square_layout(classes):
    # X = 5 cells along x, Y = 3 along y: transposing by mistake would break width/height and indices.
    spec = SimpleNamespace(lower=(1.0, 2.0, -1.0), voxel=(0.5, 0.5, 0.5), bev_shape=(5, 3))
    grid = np.zeros((5, 3), np.int8)
    grid[4, 0], grid[0, 2], grid[3, 1] = 10, 20, 30
    msg = ma.numpy_to_occupancy_grid(grid, spec, classes.header("map"), classes)
    assert (msg.info.width, msg.info.height) == (5, 3)
    data = list(np.asarray(msg.data))
    assert data[0 * 5 + 4] == 10 and data[2 * 5 + 0] == 20 and data[1 * 5 + 3] == 30
    assert (msg.info.origin.position.x, msg.info.origin.position.y) == (1.0, 2.0)
    np.testing.assert_array_equal(ma.occupancy_grid_to_numpy(msg).grid, grid)


def test_occupancy_grid_explicit_geometry_and_rosbags_cdr():
    bag = ma.rosbags_classes()
    grid = np.array([[0, 50], [100, -1], [7, 8]], np.int8)  # X=3, Y=2
    msg = ma.numpy_to_occupancy_grid(grid, None, bag.header("odom", (1, 2)), bag, resolution=0.25,
                                     origin=(-1.0, -0.5, 0.1))
    raw = bag.typestore.serialize_cdr(msg, msg.__msgtype__)
    back = ma.occupancy_grid_to_numpy(bag.typestore.deserialize_cdr(raw, msg.__msgtype__))
    np.testing.assert_array_equal(back.grid, grid)
    assert back.resolution == 0.25 and back.origin == (-1.0, -0.5, 0.1)


def test_occupancy_grid_errors(classes):
    spec, hdr = GridSpec(), classes.header("lidar")
    with pytest.raises(AdapterError, match=r"values must be 0..100 or -1, got -2..0"):
        ma.numpy_to_occupancy_grid(np.full((128, 128), -2, np.int8) * np.eye(128, dtype=np.int8), spec, hdr, classes)
    with pytest.raises(AdapterError, match="got 0..101"):
        ma.numpy_to_occupancy_grid(np.eye(128, dtype=np.int16) * 101, spec, hdr, classes)
    with pytest.raises(AdapterError, match="expected an integer grid"):
        ma.numpy_to_occupancy_grid(np.zeros((128, 128), np.float32), spec, hdr, classes)
    with pytest.raises(AdapterError, match=r"array shape \(128, 64\) != spec.bev_shape \(128, 128\)"):
        ma.numpy_to_occupancy_grid(np.zeros((128, 64), np.int8), spec, hdr, classes)
    with pytest.raises(AdapterError, match="vx == vy"):
        ma.numpy_to_occupancy_grid(np.zeros((128, 64), np.int8), GridSpec(voxel_size=(0.4, 0.8, 0.4)), hdr, classes)
    with pytest.raises(AdapterError, match="give a GridSpec-like spec or both"):
        ma.numpy_to_occupancy_grid(np.zeros((2, 2), np.int8), None, hdr, classes, resolution=0.4)
    msg = ma.numpy_to_occupancy_grid(np.zeros((4, 2), np.int8), None, hdr, classes, resolution=1, origin=(0, 0))
    msg.info.width = 5
    with pytest.raises(AdapterError, match=r"data has 8 cells, width 5 \* height 2 = 10"):
        ma.occupancy_grid_to_numpy(msg)


# ---- Image -----------------------------------------------------------------------------------

def test_height_image_32fc1_same_cells_as_grid(classes):
    height = np.arange(15, dtype=np.float32).reshape(5, 3) / 4  # [X=5, Y=3]
    msg = ma.numpy_to_image(height, "32FC1", classes.header("lidar"), classes)
    assert (msg.width, msg.height, msg.step, msg.is_bigendian) == (5, 3, 20, 0)
    raw = bytes(msg.data)
    for i, j in [(0, 0), (4, 0), (0, 2), (3, 1)]:  # pixel row j, column i = cell (i, j) = grid index j*X+i
        assert struct.unpack_from("<f", raw, (j * 5 + i) * 4)[0] == height[i, j]
    back = ma.image_to_numpy(msg)
    assert back.dtype == np.float32 and back.shape == (5, 3)
    np.testing.assert_array_equal(back, height)
    assert ma.image_to_numpy(msg, layout="image").shape == (3, 5)


def test_mono8_and_rgb8(classes):
    seg = np.array([[0, 1], [2, 3], [4, 6]], np.uint8)  # [X=3, Y=2] class ids
    m = ma.numpy_to_image(seg, "mono8", classes.header("lidar"), classes)
    assert bytes(m.data) == bytes([0, 2, 4, 1, 3, 6]) and m.step == 3
    np.testing.assert_array_equal(ma.image_to_numpy(m), seg)
    rgb = np.zeros((3, 2, 3), np.uint8)
    rgb[2, 1] = (255, 128, 7)
    m = ma.numpy_to_image(rgb, "rgb8", classes.header("lidar"), classes)
    assert m.step == 9 and bytes(m.data)[(1 * 3 + 2) * 3:(1 * 3 + 2) * 3 + 3] == bytes([255, 128, 7])
    np.testing.assert_array_equal(ma.image_to_numpy(m), rgb)


def test_image_decode_step_padding_and_big_endian():
    # 2 rows of 2 big-endian float32, each row padded to 12 bytes.
    data = struct.pack(">ff4x", 1.5, -2.0) + struct.pack(">ff4x", 3.0, 4.25)
    msg = SimpleNamespace(header=SimpleNamespace(frame_id="cam"), height=2, width=2, encoding="32FC1",
                          is_bigendian=1, step=12, data=data)
    assert ma.image_to_numpy(msg, layout="image").tolist() == [[1.5, -2.0], [3.0, 4.25]]
    assert ma.image_to_numpy(msg).tolist() == [[1.5, 3.0], [-2.0, 4.25]]  # grid layout [X, Y]
    msg.data = data[:-5]
    with pytest.raises(AdapterError, match=r"data has 19 bytes, height 2 \* step 12 needs 24"):
        ma.image_to_numpy(msg)


def test_image_errors(classes):
    hdr = classes.header("lidar")
    with pytest.raises(AdapterError, match="unsupported encoding"):
        ma.numpy_to_image(np.zeros((2, 2), np.uint8), "yuv422", hdr, classes)
    with pytest.raises(AdapterError, match="values 0..300 do not fit uint8"):
        ma.numpy_to_image(np.array([[0, 300]]), "mono8", hdr, classes)
    with pytest.raises(AdapterError, match=r"expected \[X, Y, 3\]"):
        ma.numpy_to_image(np.zeros((2, 2), np.uint8), "rgb8", hdr, classes)
    with pytest.raises(AdapterError, match="expected an integer array"):
        ma.numpy_to_image(np.zeros((2, 2), np.float32), "mono8", hdr, classes)
    bad = SimpleNamespace(header=SimpleNamespace(frame_id="cam"), height=2, width=4, encoding="mono8",
                          is_bigendian=0, step=3, data=bytes(8))
    with pytest.raises(AdapterError, match="step 3 < width 4"):
        ma.image_to_numpy(bad)
