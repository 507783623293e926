"""Real-bag semantic labels: SemanticKITTI ids -> rolls classes, voxel majority vote, and the
same occ_gt / bev_labels rules as the simulator's ground truth."""
import numpy as np
import pytest

from rolls_core.labels.frame import occupancy_gt
from rolls_core.errors import RollsError
from rolls_core.grid import GridSpec
from rolls_core.labels.semantic import label_lut, lidar_label_gt_points, load_label_table, map_point_labels

GRID = GridSpec(x_range=(0.0, 4.0), y_range=(-2.0, 2.0), z_range=(-2.0, 2.0), voxel_size=1.0)  # 4 x 4 x 4


def test_semantic_kitti_ids_by_hand():
    raw = np.array([10, 40, 50, 30, 70, 80, 0, 99, 123, 252, 31, 72, 81, 51], dtype=np.uint32)
    #               car road bldg person veg pole unl other unknown moving-car bicyclist terrain sign fence
    assert map_point_labels(raw).tolist() == [3, 1, 2, 4, 5, 6, 0, 0, 0, 3, 4, 1, 6, 2]
    # upper 16 bits are the instance id: car instance 7 is still a car
    assert map_point_labels(np.array([(7 << 16) | 10, (2 << 16) | 48], dtype=np.uint32)).tolist() == [3, 1]
    # a decoder that read the field as float32
    assert map_point_labels(np.array([10.0, 40.0], dtype=np.float32)).tolist() == [3, 1]
    with pytest.raises(RollsError, match="non-negative integers"):
        map_point_labels(np.array([10.5]))
    with pytest.raises(RollsError, match="negative label"):
        map_point_labels(np.array([-1], dtype=np.int32))


def test_own_table_from_yaml(tmp_path):
    path = tmp_path / "table.yaml"
    path.write_text("1: 3\n2: 1\n7: 6\n")
    table = load_label_table(path)
    assert table == {1: 3, 2: 1, 7: 6}
    assert map_point_labels([1, 2, 7, 8], label_lut(table)).tolist() == [3, 1, 6, 0]
    path.write_text("1: 300\n")
    with pytest.raises(RollsError, match="table.yaml.*out of range"):
        load_label_table(path)


def test_voxel_vote_and_ground_truth_rules():
    # voxel (1, 2, 0) [x 1..2, y 0..1, z -2..-1]: car, car, road -> car
    # voxel (1, 2, 1) above it: unlabeled, unlabeled, vegetation -> vegetation (unlabeled does not vote)
    # voxel (3, 0, 0): unlabeled only -> occupied but unlabeled (255 in occ_gt)
    # voxel (0, 3, 0): road; one point outside the grid is dropped
    pts = np.array([[1.2, 0.5, -1.5], [1.8, 0.2, -1.2], [1.5, 0.9, -1.9],
                    [1.5, 0.5, -0.5], [1.1, 0.1, -0.9], [1.9, 0.9, -0.1],
                    [3.5, -1.5, -1.5],
                    [0.5, 1.5, -1.5], [9.0, 0.0, 0.0]])
    classes = map_point_labels(np.array([10, 10, 40, 0, 0, 70, 0, 40, 10], dtype=np.uint32))
    gt = lidar_label_gt_points(pts, classes, GRID)
    got = {tuple(GRID.point_to_index(r[None, :3])[0]): int(r[3]) for r in gt}
    assert got == {(1, 2, 0): 3, (1, 2, 1): 5, (3, 0, 0): 0, (0, 3, 0): 1}
    assert np.allclose(gt[:, :3] % 1.0, 0.5)  # voxel centres
    occ, bev = occupancy_gt(gt, GRID)
    assert occ[1, 2, 0] == 3 and occ[1, 2, 1] == 5 and occ[3, 0, 0] == 255 and occ[0, 3, 0] == 1
    assert int((occ > 0).sum()) == 4
    # BEV: the highest non-ground voxel of the column wins; ground-only columns are ground
    assert bev[1, 2] == 5 and bev[0, 3] == 1 and bev[3, 0] == 255 and bev[2, 2] == 0


def test_tie_goes_to_the_smaller_class_and_bad_shapes():
    pts = np.array([[0.5, 0.5, 0.5], [0.5, 0.5, 0.5]])
    gt = lidar_label_gt_points(pts, np.array([6, 2]), GRID)
    assert gt.shape == (1, 4) and gt[0, 3] == 2
    assert lidar_label_gt_points(np.zeros((0, 3)), np.zeros(0), GRID).shape == (0, 4)
    with pytest.raises(RollsError, match="classes"):
        lidar_label_gt_points(pts, np.array([1]), GRID)


def test_palette_by_hand():
    from rolls_core.eval.palette import colorize

    rgb = colorize(np.array([[0, 3], [255, 42]], dtype=np.uint8))
    assert rgb.shape == (2, 2, 3) and rgb.dtype == np.uint8
    assert rgb[0, 0].tolist() == [0, 0, 0] and rgb[0, 1].tolist() == [0, 0, 142]  # empty black, vehicle blue
    assert rgb[1, 0].tolist() == [255, 255, 255] and rgb[1, 1].tolist() == [255, 0, 255]  # unlabeled, foreign id
    assert colorize(np.array([4, 6])).tolist() == [[220, 20, 60], [153, 153, 153]]  # int64 input
    assert colorize(np.array([254], np.uint8)).tolist() == [[96, 96, 96]]  # not observed (real-bag labels)
    with pytest.raises(RollsError, match="0..255"):
        colorize(np.array([300]))
