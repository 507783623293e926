"""``pointcloud2_to_features(..., extra=...)``: per-point extra fields (e.g. a SemanticKITTI
``label``) aligned with the kept rows, in their own type. Clouds are packed with ``struct``."""
import struct

import numpy as np
import pytest

import msg_adapters as ma
from msg_adapters import AdapterError

from test_msg_adapters import FLAVOURS, cloud

F32, U16, U32 = 7, 4, 6
# an Ouster-like labelled LiDAR point: x y z intensity (f32), ring (u16), 2 bytes pad, label (u32)
FIELDS = [("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1), ("intensity", 12, F32, 1), ("ring", 16, U16, 1),
          ("label", 20, U32, 1)]
CAR_7 = (7 << 16) | 10  # instance 7 of class car (10)
BIG = (65535 << 16) | 40  # 4294901800: road with the largest instance id, NOT exact in float32


@pytest.fixture(scope="module", params=FLAVOURS)
def classes(request):
    return ma.rclpy_classes() if request.param == "rclpy" else ma.rosbags_classes()


def labelled(classes, rows, bigendian=False):
    e = ">" if bigendian else "<"
    return cloud(classes, FIELDS, 24, [struct.pack(e + "4fH2xI", *r) for r in rows], frame_id="lidar",
                 bigendian=bigendian)


@pytest.mark.parametrize("bigendian", [False, True])
def test_uint32_label_survives_exactly_and_follows_dropped_rows(classes, bigendian):
    rows = [(1.0, 2.0, 0.5, 10.0, 3, CAR_7), (float("nan"), 0.0, 0.0, 1.0, 4, 99),
            (4.0, -1.0, 0.0, 9.0, 5, BIG), (5.0, 0.0, float("inf"), 1.0, 6, 70), (6.0, 1.0, 2.0, 3.0, 7, 0)]
    res = ma.pointcloud2_to_features(labelled(classes, rows, bigendian), extra=("label", "ring"))
    assert res.dropped_nonfinite == 2
    np.testing.assert_array_equal(res.features[:, 0], [1.0, 4.0, 6.0])
    lab = res.extra["label"]
    assert lab.dtype == np.dtype("u4") and lab.dtype.isnative
    assert lab.tolist() == [CAR_7, BIG, 0]  # exact: BIG would round through float32 (4294901760)
    assert int(np.float32(BIG)) != BIG
    assert res.extra["ring"].dtype == np.dtype("u2") and res.extra["ring"].tolist() == [3, 5, 7]
    assert (lab & 0xFFFF).tolist() == [10, 40, 0] and (lab >> 16).tolist() == [7, 65535, 0]


def test_missing_extra_field_is_absent_and_default_is_empty(classes):
    msg = labelled(classes, [(1.0, 2.0, 0.5, 10.0, 3, 40)])
    assert ma.pointcloud2_to_features(msg).extra == {}
    res = ma.pointcloud2_to_features(msg, extra=("semantic", "label"))
    assert list(res.extra) == ["label"] and res.extra["label"].tolist() == [40]


def test_extra_is_a_copy_and_count_gt_1_gives_the_first_element(classes):
    fields = [("x", 0, F32, 1), ("y", 4, F32, 1), ("z", 8, F32, 1), ("label", 12, U32, 2)]
    rows = [struct.pack("<3f2I", 1.0, 0.0, 0.0, 40, 9), struct.pack("<3f2I", 2.0, 0.0, 0.0, 10, 8)]
    msg = cloud(classes, fields, 20, rows)
    res = ma.pointcloud2_to_features(msg, extra=["label"])
    assert res.extra["label"].tolist() == [40, 10]
    assert not np.shares_memory(res.extra["label"], ma.read_points(msg))


def test_bad_extra_argument(classes):
    msg = labelled(classes, [(1.0, 2.0, 0.5, 10.0, 3, 40)])
    with pytest.raises(AdapterError, match="sequence of field names.*'label'"):
        ma.pointcloud2_to_features(msg, extra="label")
    with pytest.raises(AdapterError, match="must be strings"):
        ma.pointcloud2_to_features(msg, extra=(3,))


def test_empty_cloud_with_extra(classes):
    empty = np.zeros(0, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "<u4")])
    res = ma.pointcloud2_to_features(ma.numpy_to_pointcloud2(empty, classes.header("lidar"), classes=classes),
                                     extra=("label",))
    assert res.features.shape == (0, 5) and res.extra["label"].shape == (0,) and res.extra["label"].dtype == "u4"
