"""Real-bag ground truth from the LiDAR's per-point ``label`` field: observed-free rays, unknown
(254) voxels ignored by the loss and every metric, SemanticKITTI uint32 ids with instance bits
through a bag, label tables, and simulated bags whose GT topic is withheld."""
import math

import numpy as np
import pytest
import torch

from rolls_core.config import from_dict
from rolls_core.data import LabelsConfig, RollsDataset, build_cache
from rolls_core.data.bags import iter_paired_scans
from rolls_core.labels.frame import lidar_occupancy_gt, occupancy_gt
from rolls_core.data.dataset import rotate_yaw
from rolls_core.errors import RollsError
from rolls_core.eval.downstream import DownstreamScores, geometry_counts
from rolls_core.grid import GridSpec
from rolls_core.labels.semantic import UNKNOWN, observed_free
from rolls_core.model.downstream import build_net
from simdata import make_sim_bag
from test_data_bags import MS, small_cfg, write_bag
from test_downstream import GRID as DGRID, SMALL, make_gt_cache, small_config

TINY = GridSpec(x_range=(0.0, 4.0), y_range=(-2.0, 2.0), z_range=(-2.0, 2.0), voxel_size=1.0)  # 4 x 4 x 4
RNG = np.random.default_rng(0)


def free_set(free):
    return {tuple(int(v) for v in ijk) for ijk in np.argwhere(free)}


# ---- observed free: rays by hand ------------------------------------------------------------
def test_a_ray_frees_the_voxels_before_its_return_and_stops_at_the_grid():
    o = np.array([0.0, 0.5, 0.5])  # voxel (0, 2, 2)
    # return at x = 3.5, margin 0.6: samples up to x = 2.9 -> voxels x 0, 1, 2 (2 samples of 0.5 m each)
    f = observed_free(np.array([[3.5, 0.5, 0.5]]), o, TINY, RNG, free_margin=0.6)
    assert free_set(f) == {(0, 2, 2), (1, 2, 2), (2, 2, 2)}
    # a return beyond the grid: the ray frees everything up to the grid's far face
    assert free_set(observed_free(np.array([[10.0, 0.5, 0.5]]), o, TINY, RNG)) == {(i, 2, 2) for i in range(4)}
    # the sensor outside the grid: sampling starts where the ray enters it (x = 0)
    f = observed_free(np.array([[3.5, 0.5, 0.5]]), np.array([-5.0, 0.5, 0.5]), TINY, RNG, free_margin=0.6)
    assert free_set(f) == {(0, 2, 2), (1, 2, 2), (2, 2, 2)}
    # max_rays: one of two rays (different rows) is used
    two = np.array([[3.5, 0.5, 0.5], [3.5, -1.5, 0.5]])
    assert len(free_set(observed_free(two, o, TINY, RNG, max_rays=1, free_margin=0.6))) == 3
    assert len(free_set(observed_free(two, o, TINY, RNG, max_rays=2, free_margin=0.6))) == 6
    with pytest.raises(RollsError, match="ground needs one flag per point"):
        observed_free(two, o, TINY, RNG, ground=[True])


def test_rays_onto_ground_stop_one_voxel_height_above_it():
    # from (0.5, 0.5, -0.5) down onto the ground at (7.5, 0.5, -1.9): the ray enters the ground's
    # layer (z < -1) at x = 3, four voxels before the one it hits. With the ground rule it stops
    # where it is 1 m (a voxel height) above the return: t = d - 1 / |u_z|, at x = 2.5, z = -0.9.
    grid = GridSpec(x_range=(0.0, 8.0), y_range=(-2.0, 2.0), z_range=(-2.0, 2.0), voxel_size=1.0)
    o, p = np.array([0.5, 0.5, -0.5]), np.array([[7.5, 0.5, -1.9]])
    plain = observed_free(p, o, grid, RNG, free_margin=0.4)
    ground = observed_free(p, o, grid, RNG, free_margin=0.4, ground=[True])
    assert {(3, 2, 0), (4, 2, 0), (5, 2, 0), (6, 2, 0)} <= free_set(plain)  # voxels that hold the ground surface
    assert {(0, 2, 1), (1, 2, 1)} <= free_set(ground) <= {(0, 2, 1), (1, 2, 1), (2, 2, 1)}


# ---- occ_gt / bev_labels from labelled LiDAR by hand -----------------------------------------
def test_lidar_ground_truth_by_hand():
    o = np.array([0.5, 0.5, 0.5])
    pts = np.array([[2.5, 0.5, 0.5], [2.4, 0.6, 0.4], [0.5, -1.5, -1.5]])  # a car voxel (2, 2, 2), one ground point
    occ, bev = lidar_occupancy_gt(pts, np.array([3, 3, 1], np.uint8), o, TINY, RNG, free_margin=0.4)
    assert occ[2, 2, 2] == 3 and occ[0, 0, 0] == 1
    # the car's ray (from x = 0.5 to 2.1) frees (0, 2, 2) and (1, 2, 2); the ground ray stops
    # 1 m of height above the ground, at z = -0.5: it frees the sensor's voxel and (0, 1, 1)
    assert occ[0, 2, 2] == 0 and occ[1, 2, 2] == 0 and occ[0, 1, 1] == 0
    assert int((occ == 0).sum()) == 3 and int((occ == UNKNOWN).sum()) == 64 - 5
    assert occ[3, 2, 2] == UNKNOWN  # behind the car: never seen
    # BEV: the hit columns as in occupancy_gt; every other column unknown, even the ones rays crossed
    assert bev[2, 2] == 3 and bev[0, 0] == 1 and bev[0, 2] == UNKNOWN and int((bev == UNKNOWN).sum()) == 14


def test_unknown_is_ignored_by_loss_and_metrics(tmp_path):
    # geometry: predicted occupied everywhere; truth 1 occupied, 1 free, 2 unknown -> tp 1, fp 1, fn 0
    assert geometry_counts(np.array([3, 3, 3, 3]), np.array([1, 0, UNKNOWN, UNKNOWN])).tolist() == [1, 1, 0]
    assert geometry_counts(np.array([0, 3]), np.array([255, UNKNOWN])).tolist() == [0, 0, 1]  # 255 is occupied
    # the loss: unknown cells are not scored (as 255); uniform logits -> CE log 7 per scored cell
    from rolls_core.train.objectives import OccPred

    cache = make_gt_cache(tmp_path, 1)
    dist = type("D", (), {"share": staticmethod(lambda n: torch.tensor(1.0))})()
    obj = OccPred(small_config(cache, "occ_pred"), DGRID, dist)
    target = obj.target({"occ_gt": torch.tensor([[[[0, 1, UNKNOWN, 255]]]], dtype=torch.uint8)})
    assert target.tolist() == [[[[0, 1, 255, 255]]]]
    ce, denom = obj.cross_entropy(torch.zeros(1, 7, 1, 1, 4), target)
    assert denom.item() == 2 and ce.item() == pytest.approx(2 * math.log(7), rel=1e-6)
    # rolls eval / validation scores: a head that always says "vehicle" against a half-unknown grid
    torch.manual_seed(0)
    net = build_net(SMALL, DGRID, {"occ_pred": {"unet_channels": [8]}, "bev_seg": {"unet_channels": [8]}}).eval()
    Z = DGRID.shape[2]
    with torch.no_grad():
        for task, h in net.heads.items():
            h.unet.out.weight.zero_(), h.unet.out.bias.zero_()
            if task == "occ_pred":
                h.voxel.weight.zero_(), h.voxel.bias.zero_()
                h.unet.out.bias[3 * Z:4 * Z] = 5.0  # channel k * Z + z
            else:
                h.unet.out.bias[3] = 5.0
    occ = np.full(DGRID.shape, UNKNOWN, np.uint8)
    occ[:2] = 3  # 2 * 16 * 8 = 256 vehicle voxels
    occ[2:4] = 0  # 256 free voxels; the rest (12 of 16 x-slices) unknown
    bev = np.full(DGRID.bev_shape, UNKNOWN, np.uint8)
    bev[:4] = 3  # 64 vehicle cells, 192 unknown
    scores = DownstreamScores(net)
    scores.add_frame(np.zeros((0, 5), np.float32), occ, bev)
    s = scores.summary()
    assert int(np.sum(s["occ_pred"]["confusion"])) == 512 and s["occ_pred"]["iou_vehicle"] == pytest.approx(0.5)
    assert s["occ_pred"]["geometry_iou"] == pytest.approx(256 / 512)  # tp 256, fp 256 (the free ones), fn 0
    assert int(np.sum(s["bev_seg"]["confusion"])) == 64 and s["bev_seg"]["iou_vehicle"] == 1.0


def test_yaw_augmentation_keeps_unknown_and_fills_from_outside():
    grid = GridSpec(x_range=(0.0, 8.0), y_range=(-4.0, 4.0), z_range=(-2.0, 2.0), voxel_size=1.0)
    base = {"radar": np.zeros((0, 5), np.float32), "lidar": np.zeros((0, 5), np.float32),
            "queries": np.array([[4.0, 0.0, 0.0]], np.float32), "query_labels": np.ones(1, np.uint8),
            "lidar_origin": np.zeros(3, np.float32)}
    occ = np.zeros(grid.shape, np.uint8)
    occ[:, :4] = UNKNOWN  # the right half unknown, the left half free
    occ[5, 6, 1] = 3
    out = rotate_yaw(dict(base, occ_gt=occ, bev_labels=occ[:, :, 0].copy()), math.radians(10), grid, RNG)
    assert out["occ_gt"][7, 0, 0] == UNKNOWN  # rotated in from outside the grid: unknown, not free
    # the car voxel: centre (5.5, 2.5) rotated by 10 degrees is (4.98, 3.42), cell (4, 7)
    assert (out["occ_gt"] == 3).sum() == 1 and out["occ_gt"][4, 7, 1] == 3
    assert out["occ_gt"][7, 1, 0] == UNKNOWN and out["occ_gt"][2, 6, 0] == 0 and out["bev_labels"][7, 1] == UNKNOWN
    complete = rotate_yaw(dict(base, occ_gt=np.where(occ == UNKNOWN, 1, occ).astype(np.uint8)), math.radians(10),
                          grid, RNG)
    assert complete["occ_gt"][7, 0, 0] == 0 and UNKNOWN not in complete["occ_gt"]  # simulator GT: as before


# ---- a bag with SemanticKITTI uint32 labels ----------------------------------------------------
LABELLED_DT = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("label", "<u4")])
RAW = [(7 << 16) | 10, 40, 50, 30, 70, 80, 0, 123, (65535 << 16) | 40, 252]
#      car inst. 7  road bldg person veg pole unl unknown-id road inst. 65535 moving-car
CLASSES = [3, 1, 2, 4, 5, 6, 0, 0, 1, 3]
CENTRES = np.array([[10.2, -2.2 + 0.8 * k, 0.0] for k in range(len(RAW))])  # voxel centres (25, 58 + 2k, 7)


def labelled_scan(k):
    a = np.zeros(2 * len(RAW), LABELLED_DT)  # two points per voxel, 5 cm apart
    xyz = np.repeat(CENTRES, 2, axis=0) + np.tile([[0.05, 0.0, 0.0], [-0.05, 0.05, 0.0]], (len(RAW), 1))
    a["x"], a["y"], a["z"] = xyz.T
    a["intensity"], a["label"] = 10.0, np.repeat(RAW, 2)
    return a


def test_semantic_kitti_bag_maps_ids_exactly(tmp_path):
    bag = write_bag(tmp_path / "kitti", [0], [0], lidar_scan=labelled_scan)
    cfg = small_cfg(label_table="semantic_kitti")
    scan = next(iter_paired_scans(bag, cfg))
    assert scan.lidar_labels.dtype == np.uint8 and scan.lidar_labels.tolist() == np.repeat(CLASSES, 2).tolist()
    man = build_cache([bag], tmp_path / "cache", cfg, progress=False, log=lambda m: None)
    assert man["bags"][0]["gt_source"] == "lidar_labels" and man["has_gt"]
    f = RollsDataset(tmp_path / "cache").frame(0)
    idx = cfg.grid.point_to_index(CENTRES)
    assert idx[0].tolist() == [25, 58, 7]
    occ, bev = f["occ_gt"], f["bev_labels"]
    assert occ[idx[:, 0], idx[:, 1], idx[:, 2]].tolist() == [3, 1, 2, 4, 5, 6, 255, 255, 1, 3]
    assert bev[idx[:, 0], idx[:, 1]].tolist() == [3, 1, 2, 4, 5, 6, 255, 255, 1, 3]
    # half way along a ray: observed free; beyond a return: unknown
    half, behind = cfg.grid.point_to_index(CENTRES[:1] * 0.5)[0], cfg.grid.point_to_index(CENTRES[:1] * 2)[0]
    assert occ[tuple(half)] == 0 and occ[tuple(behind)] == UNKNOWN
    assert int((occ == 0).sum()) > 100 and int((occ == UNKNOWN).sum()) > 0.9 * occ.size


def test_label_table_yaml_path_and_bad_tables(tmp_path):
    bag = write_bag(tmp_path / "kitti", [0], [0], lidar_scan=labelled_scan)
    table = tmp_path / "table.yaml"
    table.write_text("10: 6\n40: 2\n")  # car -> pole, road -> building, the rest unlabeled
    cfg = small_cfg(label_table=str(table))
    scan = next(iter_paired_scans(bag, cfg))
    assert scan.lidar_labels.tolist() == np.repeat([6, 2, 0, 0, 0, 0, 0, 0, 2, 0], 2).tolist()
    build_cache([bag], tmp_path / "cache", cfg, progress=False, log=lambda m: None)
    table.write_text("10: 5\n")  # an edited table rebuilds the cache
    assert not build_cache([bag], tmp_path / "cache", cfg, progress=False, log=lambda m: None)["reused"]
    table.write_text("10: 300\n")
    with pytest.raises(RollsError, match=r"table\.yaml.*out of range") as e:
        small_cfg(label_table=str(table))
    assert "\n" not in str(e.value)
    table.write_text("- 10\n")
    with pytest.raises(RollsError, match=r"table\.yaml.*mapping"):
        small_cfg(label_table=str(table))
    with pytest.raises(RollsError, match=r"label_table: 'nope\.yaml' is neither semantic_kitti nor rolls"):
        small_cfg(label_table="nope.yaml")


def test_cloud_without_the_field_or_field_disabled_gives_no_ground_truth(tmp_path):
    plain = write_bag(tmp_path / "plain", [0, 100 * MS], [0, 100 * MS])  # wall_scan: no label field
    man = build_cache([plain], tmp_path / "c1", small_cfg(), progress=False, log=lambda m: None)
    assert man["bags"][0]["status"] == "ok" and man["bags"][0]["gt_source"] == "none" and not man["has_gt"]
    assert man["bags"][0]["lidar_label_scans"] == 0 and "occ_gt" not in RollsDataset(tmp_path / "c1").frame(0)
    labelled = write_bag(tmp_path / "kitti", [0], [0], lidar_scan=labelled_scan)
    man = build_cache([labelled], tmp_path / "c2", small_cfg(lidar_label_field=None), progress=False,
                      log=lambda m: None)
    assert man["bags"][0]["gt_source"] == "none" and not man["has_gt"]


# ---- a simulated bag with its GT topic withheld -----------------------------------------------
def test_simulated_bag_labels_from_the_lidar_agree_with_the_simulator_gt(tmp_path):
    bag = make_sim_bag(tmp_path, frames=2)
    cfg = from_dict(LabelsConfig, {"data": {"gt_topic": "/not/recorded", "label_table": "rolls"},
                                   "queries": {"num_queries": 128}})
    man = build_cache([bag], tmp_path / "cache", cfg, progress=False, log=lambda m: None)
    assert man["bags"][0]["gt_source"] == "lidar_labels" and man["has_gt"]
    sim = {s.index: occupancy_gt(s.gt, cfg.grid) for s in iter_paired_scans(bag, from_dict(LabelsConfig, {}))}
    ds = RollsDataset(tmp_path / "cache")
    hit = hit_occ = labelled = agree = free = free_ok = col = col_ok = 0
    for i in range(len(ds)):
        f = ds.frame(i)
        occ, bev = f["occ_gt"], f["bev_labels"]
        s_occ, s_bev = sim[int(f["frame_id"].split(":")[1])]
        h = (occ != 0) & (occ != UNKNOWN)
        lab = h & (occ != 255)
        hit, hit_occ = hit + h.sum(), hit_occ + (h & (s_occ > 0)).sum()
        labelled, agree = labelled + lab.sum(), agree + (lab & (occ == s_occ)).sum()
        free, free_ok = free + (occ == 0).sum(), free_ok + ((occ == 0) & (s_occ == 0)).sum()
        k = bev != UNKNOWN
        col, col_ok = col + k.sum(), col_ok + (k & (bev == s_bev)).sum()
        assert (occ == UNKNOWN).any() and (bev == UNKNOWN).any()
    # measured on this bag (32 beams): 98 % of hit voxels occupied in the simulator's GT, 97 % of
    # their classes equal, 99 % of the observed-free voxels free, 97 % of the known BEV columns equal
    assert hit > 1000 and hit_occ / hit > 0.95 and agree / labelled > 0.93
    assert free > 20000 and free_ok / free > 0.97
    assert col > 1000 and col_ok / col > 0.93
    # the simulator's own GT topic still wins when present: complete, no unknown
    man = build_cache([bag], tmp_path / "gt", from_dict(LabelsConfig, {"queries": {"num_queries": 128}}),
                      progress=False, log=lambda m: None)
    assert man["bags"][0]["gt_source"] == "gt_topic"
    assert UNKNOWN not in RollsDataset(tmp_path / "gt").frame(0)["occ_gt"]


def test_rolls_eval_scores_downstream_heads_against_lidar_labels_without_a_gt_topic(tmp_path):
    import json

    from rosbags.convert import convert

    from rolls_core import checkpoint
    from rolls_core.cli import main
    from rolls_core.labels.frame import frame_ground_truth, frame_rng
    from test_downstream_eval import GRID as EGRID, SMALL as ESMALL

    sim = make_sim_bag(tmp_path / "m", frames=2)
    bag = tmp_path / f"{sim.name}.bag"  # the ROS 1 twin without /eval/occupancy_gt
    convert([sim], bag, "", 0, None, "file", None, None, [],
            ["/radar/points", "/lidar/points", "/lidar/points_clean", "/tf_static"], [], [])
    torch.manual_seed(0)
    net = build_net(ESMALL, EGRID, {"bev_seg": {"unet_channels": [8], "bev_stride": 2},
                                    "occ_pred": {"unet_channels": [8]}}).eval()
    ckpt = checkpoint.save(tmp_path / "seg.pt", net, stage="bev_seg")
    assert main(["eval", "--quiet", "--no-figures", "--checkpoint", f"seg={ckpt}", "--bag", str(bag),
                 "--out", str(tmp_path / "report")]) == 0
    res = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert res["gt_source"] == {sim.name: {"lidar_labels": 2}}
    assert "IoU" not in res["mean"]["raw_radar"]  # occupancy IoU needs the complete simulator GT
    # exactly the known, labelled cells of the cache's own ground truth are scored
    cfg = from_dict(LabelsConfig, {"grid": EGRID.to_dict()})
    occ_cells = bev_cells = 0
    for scan in iter_paired_scans(bag, cfg):
        occ, bev, source = frame_ground_truth(scan.lidar, np.zeros(3), cfg, frame_rng(0, sim.name, scan.index, 1),
                                              scan.gt, scan.lidar_labels)
        assert source == "lidar_labels" and (occ == UNKNOWN).any()
        occ_cells += int(((occ != 255) & (occ != UNKNOWN)).sum())
        bev_cells += int(((bev != 255) & (bev != UNKNOWN)).sum())
    down = res["downstream"]["seg"]
    assert int(np.sum(down["occ_pred"]["confusion"])) == occ_cells > 0
    assert int(np.sum(down["bev_seg"]["confusion"])) == bev_cells > 0
