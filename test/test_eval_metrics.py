"""Evaluation metrics on clouds and grids small enough to check by hand."""
import math

import numpy as np
import pytest

from rolls_core.errors import RollsError
from rolls_core.eval.metrics import (CloudIndex, FrameMetrics, MeasuredClouds, NearField, average_sequences,
                                     chamfer_distance, depth_errors, evaluate_frame, frame_metrics, mean_iou,
                                     near_field_chamfer_distance, occupancy_iou, per_class_iou)
from rolls_core.eval.render import render_depth
from rolls_core.grid import GridSpec


def test_wall_at_10m_predicted_at_11m_depth_errors():
    assert depth_errors([11.0], [10.0]) == pytest.approx((1.0, 0.1))
    # Two rays: |err| = 1 and 2 -> L2 = 1.5; relative 0.1 and 0.1 -> AR = 0.1.
    assert depth_errors([11.0, 22.0], [10.0, 20.0]) == pytest.approx((1.5, 0.1))


def test_chamfer_by_hand():
    g = np.array([[10.0, 0.0, 0.0], [10.0, 1.0, 0.0]])
    p = np.array([[11.0, 0.0, 0.0], [11.0, 1.1, 0.0]])
    # p->g: 1 and 1 + 0.01; g->p: 1 and 1.01 (not 2 to the farther point): CD = 1.005 m^2.
    assert chamfer_distance(p, g) == pytest.approx(1.005)
    assert chamfer_distance(g, p) == pytest.approx(1.005)
    assert chamfer_distance(g, g) == 0.0


def test_rendered_wall_at_11m_against_measured_wall_at_10m():
    grid = GridSpec()
    occ = np.zeros(grid.shape, np.float32)
    occ[27], occ[28:] = 0.5, 1.0  # 0 at centre x = 10.6 rising to 0.5 at 11.0: surface at x = 11
    measured = np.array([[10.0, 0.0, 0.0], [10.0, 1.0, 0.0]])
    m = frame_metrics(render_depth(occ, grid, [0, 0, 0], measured))
    # The rendered points are 1.1 p: (11, 0, 0) and (11, 1.1, 0), the clouds of test_chamfer_by_hand.
    assert m["AR"] == pytest.approx(0.1, abs=1e-4)
    assert m["L2"] == pytest.approx((1.0 + 0.1 * math.sqrt(101)) / 2, abs=1e-3)
    assert m["CD"] == pytest.approx(1.005, abs=1e-3)
    assert m["NFCD"] == pytest.approx(1.005, abs=1e-3)  # all in the near field
    assert m["rays"] == 2 and m["hit_fraction"] == 1.0
    # The same through evaluate_frame, with an IoU against a ground-truth wall at x >= 10 m
    # (slabs 25..127); predicted slabs 27..127 (0.5 counts at threshold 0.5): IoU = 101 / 103.
    gt = np.zeros(grid.shape, np.uint8)
    gt[25:] = 2
    e = evaluate_frame(occ, grid, [0, 0, 0], measured, occupancy_gt=gt)
    assert e["CD"] == pytest.approx(m["CD"]) and e["IoU"] == pytest.approx((128 - 27) / (128 - 25))


def test_nfcd_crops_each_cloud_separately():
    g = np.array([[10.0, 0.0, 0.0], [40.0, 0.0, 0.0]])
    p = np.array([[10.5, 0.0, 0.0], [40.0, 0.0, 0.0]])
    assert chamfer_distance(p, g) == pytest.approx(0.125)        # 1/2 (0.25/2 + 0.25/2)
    assert near_field_chamfer_distance(p, g) == pytest.approx(0.25)  # only (10.5) vs (10)
    # A far-only rendered point changes CD but not NFCD.
    p_far = np.vstack([p, [[45.0, 10.0, 0.0]]])
    assert chamfer_distance(p_far, g) != pytest.approx(0.125)
    assert near_field_chamfer_distance(p_far, g) == pytest.approx(0.25)
    # Separate crops: the rendered (25, 0, 0) stays, its measured partner (26, 0, 0) is cropped,
    # so it is matched to (10, 0, 0): 1/2 ((0 + 225) / 2 + 0) = 56.25 (a paired crop would give 0).
    g2 = np.array([[10.0, 0.0, 0.0], [26.0, 0.0, 0.0]])
    p2 = np.array([[10.0, 0.0, 0.0], [25.0, 0.0, 0.0]])
    assert near_field_chamfer_distance(p2, g2) == pytest.approx(56.25)
    # |y| bound and a configurable crop.
    assert NearField().mask(np.array([[1.0, 12.7, 0], [1.0, -12.9, 0], [25.7, 0, 0]])).tolist() == [True, False, False]
    assert near_field_chamfer_distance(p, g, NearField(x_max=50.0)) == pytest.approx(0.125)


def test_empty_clouds_are_nan_not_errors():
    empty = np.zeros((0, 3))
    one = np.array([[1.0, 0.0, 0.0]])
    assert math.isnan(chamfer_distance(empty, one))
    assert math.isnan(chamfer_distance(one, empty))
    assert math.isnan(near_field_chamfer_distance(np.array([[30.0, 0, 0]]), one))  # rendered crop is empty
    assert all(math.isnan(v) for v in depth_errors([], []))
    grid = GridSpec()
    m = frame_metrics(render_depth(np.zeros(grid.shape, np.float32), grid, [0, 0, 0], np.array([[60.0, 0, 0]])))
    assert m["rays"] == 0 and all(math.isnan(m[k]) for k in ("CD", "NFCD", "AR", "L2", "hit_fraction"))


def test_bad_metric_input_raises():
    with pytest.raises(RollsError, match="differ in length"):
        depth_errors([1.0, 2.0], [1.0])
    with pytest.raises(RollsError, match="<= 0"):
        depth_errors([1.0], [0.0])
    with pytest.raises(RollsError, match="NaN"):
        chamfer_distance(np.array([[np.nan, 0, 0]]), np.zeros((1, 3)))
    with pytest.raises(RollsError, match="shape"):
        occupancy_iou(np.zeros((2, 2, 2)), np.zeros((2, 2, 1)))


def test_occupancy_iou_by_hand():
    pred = np.array([0.9, 0.4, 0.6, 0.1]).reshape(2, 2, 1)
    gt = np.array([1, 3, 0, 0], np.uint8).reshape(2, 2, 1)  # any class id counts as occupied
    # P = {0, 2}, G = {0, 1}: intersection 1, union 3.
    assert occupancy_iou(pred, gt) == pytest.approx(1 / 3)
    assert occupancy_iou(pred, gt, threshold=0.35) == pytest.approx(2 / 3)  # P = {0, 1, 2}
    mask = np.array([True, True, False, False]).reshape(2, 2, 1)
    assert occupancy_iou(pred, gt, mask=mask) == pytest.approx(1 / 2)
    assert math.isnan(occupancy_iou(np.zeros((2, 2, 1)), np.zeros((2, 2, 1), np.uint8)))


def test_per_class_iou_and_miou_by_hand():
    pred = np.array([0, 1, 1, 2, 2, 2])
    gt = np.array([0, 1, 2, 2, 2, 1])
    iou = per_class_iou(pred, gt, num_classes=4)
    # class 0: 1/1; class 1: TP {1}, union {1, 2, 5}; class 2: TP {3, 4}, union {2, 3, 4, 5}; class 3 absent.
    np.testing.assert_allclose(iou[:3], [1.0, 1 / 3, 1 / 2])
    assert math.isnan(iou[3])
    assert mean_iou(iou, classes=range(1, 4)) == pytest.approx((1 / 3 + 1 / 2) / 2)
    assert mean_iou(iou) == pytest.approx((1 + 1 / 3 + 1 / 2) / 3)
    # Ignoring ground-truth class 1 drops voxels 1 and 5.
    np.testing.assert_allclose(per_class_iou(pred, gt, 3, ignore_index=1), [1.0, 0.0, 2 / 3])
    with pytest.raises(RollsError, match="labels must lie"):
        per_class_iou(pred, gt, num_classes=2)


def test_frame_metrics_accumulator_and_sequence_mean():
    acc = FrameMetrics()
    acc.add({"CD": 1.0, "L2": 2.0, "note": "x"})
    acc.add({"CD": math.nan, "L2": 4.0})
    acc.add({"CD": 3.0, "L2": 6.0})
    s = acc.summary()
    assert s["CD"] == pytest.approx(2.0) and s["L2"] == pytest.approx(4.0)
    assert s["frames"] == 3 and s["nan_frames"] == {"CD": 1}
    assert math.isnan(FrameMetrics().summary().get("CD", math.nan))
    mean = average_sequences({"a": {"CD": 1.0, "NFCD": math.nan, "AR": 0.1, "L2": 1.0},
                              "b": {"CD": 3.0, "NFCD": 0.5, "AR": 0.3, "L2": 2.0}})
    assert mean == pytest.approx({"CD": 2.0, "NFCD": 0.5, "AR": 0.2, "L2": 1.5, "sequences": 2})


def test_chamfer_distance_of_a_cloud_of_repeated_points_by_hand():
    """1,000 copies of the origin and one point 1 m out against {origin, 3 m out}: the repeats count
    once each (the tree is built over unique rows, the means weighted by the counts)."""
    a = np.vstack([np.zeros((1000, 3)), [[1.0, 0.0, 0.0]]])
    b = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    assert chamfer_distance(a, b) == pytest.approx(0.5 * (1.0 / 1001 + (0.0 + 4.0) / 2))
    assert chamfer_distance(b, a) == pytest.approx(chamfer_distance(a, b))


def test_measured_clouds_shared_by_the_rows_of_a_frame_give_the_same_numbers():
    """Two occupancies (walls at 11 m and 15 m) scored against one frame's measured wall at 10 m with
    one shared index give exactly what each gives alone; another measured cloud is re-indexed."""
    grid = GridSpec()
    measured = np.array([[10.0, 0.0, 0.0], [10.0, 1.0, 0.0], [30.0, 5.0, 1.0]])
    shared = MeasuredClouds()
    for wall in (28, 38):
        occ = np.zeros(grid.shape, np.float32)
        occ[wall:] = 1.0
        rays = render_depth(occ, grid, [0, 0, 0], measured)
        assert frame_metrics(rays, measured=shared) == frame_metrics(rays)
    other = render_depth(np.ones(grid.shape, np.float32), grid, [0, 0, 0], measured[:2])
    assert frame_metrics(other, measured=shared) == frame_metrics(other)
    assert shared.get(other.measured_points(), NearField())[0].size == 2
    narrow = NearField(x_max=5.0)  # another crop of the same cloud is indexed again: nothing within 5 m
    a, b = frame_metrics(other, narrow, measured=shared), frame_metrics(other, narrow)
    assert math.isnan(a.pop("NFCD")) and math.isnan(b.pop("NFCD")) and a == b
    # an index stands for its cloud: the same distance as the array, and its repeats counted
    a = np.vstack([np.zeros((3, 3)), [[1.0, 0.0, 0.0]]])
    assert chamfer_distance(CloudIndex(a), measured) == chamfer_distance(a, measured)
    assert CloudIndex(a).counts.tolist() == [3.0, 1.0]
