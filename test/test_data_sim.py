"""`rolls labels` on simulated bags (test/simdata.py): extrinsics from the simulator's /tf_static,
ground truth, sqlite3 storage, a ROS 1 conversion of the same bag, and the loader over it."""
import json

import numpy as np
import pytest
import torch

from msg_adapters import pointcloud2_to_features
from rolls_core.cli import main
from rolls_core.data import RollsDataset, build_cache, collate
from rolls_core.data.bags import iter_paired_scans
from rolls_core.data.config import LabelsConfig
from rolls_core.sim import SimConfig
from rolls_core.sim.ego import Rigid
from simdata import make_sim_bag


def read_topic(bag, topic):
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as r:
        conns = [c for c in r.connections if c.topic == topic]
        return [pointcloud2_to_features(r.deserialize(raw, c.msgtype)).features for c, _, raw in r.messages(conns)]


@pytest.fixture
def sim_cache(tmp_path, capsys):
    bag = make_sim_bag(tmp_path, frames=4)
    assert main(["labels", "--bag", str(bag), "--out", str(tmp_path / "cache"), "--no-progress"]) == 0
    capsys.readouterr()
    return bag, tmp_path / "cache"


def test_sim_bag_extrinsic_is_the_simulators_and_radar_lands_in_the_base_frame(sim_cache):
    bag, cache = sim_cache
    man = json.loads((cache / "manifest.json").read_text())
    (rep,) = man["bags"]
    assert rep["status"] == "ok" and rep["unpaired_radar"] == 0 and man["frames"] == rep["radar_scans"] >= 4
    sim = SimConfig()
    expected = Rigid.from_extrinsic(sim.lidar_extrinsic).inverse() @ Rigid.from_extrinsic(sim.radar_extrinsic)
    T = np.array(rep["extrinsic"]["T_lidar_radar"])
    assert rep["extrinsic"]["source"] == "tf_static" and (rep["extrinsic"]["from"], rep["extrinsic"]["to"]) == ("radar", "lidar")
    np.testing.assert_allclose(T[:3, :3], expected.rot, atol=1e-6)
    np.testing.assert_allclose(T[:3, 3], expected.trans, atol=1e-6)
    # the grid frame base_footprint is the simulator's base_link: the LiDAR sits at its mounting pose
    assert rep["grid_frame"]["frame"] == "base_footprint" and rep["grid_frame"]["source"] == "tf_static"
    base_lidar = Rigid.from_extrinsic(sim.lidar_extrinsic)
    np.testing.assert_allclose(np.array(rep["grid_frame"]["T_grid_lidar"])[:3, 3], (1.1, 0.0, 1.85), atol=1e-9)
    np.testing.assert_allclose(np.array(rep["grid_frame"]["T_grid_lidar"])[:3, :3], base_lidar.rot, atol=1e-9)
    # the cached radar points are the bag's radar scan 0 mapped by base_link -> radar, cropped to the grid
    raw = read_topic(bag, "/radar/points")[0]
    mapped = (base_lidar @ expected).apply(raw[:, :3].astype(np.float64))
    grid = RollsDataset(cache).grid
    keep = grid.in_bounds(mapped)
    cached = RollsDataset(cache).frame(0)["radar"]
    np.testing.assert_allclose(cached[:, :3], mapped[keep], atol=1e-4)
    np.testing.assert_array_equal(cached[:, 3:], raw[keep, 3:])


def test_sim_ground_truth_is_cached_voxel_for_voxel(sim_cache):
    bag, cache = sim_cache
    ds = RollsDataset(cache)
    f = ds.frame(0)
    gt = read_topic(bag, "/eval/occupancy_gt")
    lidar_ns = f["stamps"][1]
    scans = list(iter_paired_scans(bag, LabelsConfig()))
    assert scans[0].lidar_ns == lidar_ns
    pts = gt[0]  # LiDAR scan 0 <-> GT 0 (same stamp)
    idx = ds.grid.point_to_index(pts[ds.grid.in_bounds(pts)])
    occ = f["occ_gt"]
    assert occ.sum() > 0 and np.count_nonzero(occ) == len({tuple(i) for i in idx})
    assert set(np.unique(f["bev_labels"])) <= set(range(7)) and (f["bev_labels"] == 1).any()  # ground is seen


def test_sim_loader_batch_and_maps_are_consistent(sim_cache):
    _, cache = sim_cache
    ds = RollsDataset(cache)
    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=0, collate_fn=collate)
    batch = next(iter(loader))
    assert batch["queries"].shape == (2, 8192, 3) and batch["occ_gt"].shape == (2, 128, 128, 15)
    # the LiDAR's mounting position in the base frame (float32 of 1.1, 0, 1.85)
    assert torch.equal(batch["lidar_origin"], torch.tensor([[1.1, 0.0, 1.85]] * 2))
    # labels are balanced: half occupied (the default), the rest empty
    assert float(batch["query_labels"].mean()) == pytest.approx(0.5)
    # the radar mask and the LiDAR height map overlap where the radar sees the LiDAR's surfaces
    assert int((batch["radar_mask"] & batch["height_valid"]).sum()) > 20


def test_sqlite3_and_ros1_versions_of_a_sim_bag_give_the_same_cache(tmp_path):
    from rosbags.convert import convert

    mcap = make_sim_bag(tmp_path / "m", frames=2)
    sqlite = make_sim_bag(tmp_path / "s", frames=2, storage="sqlite3")
    sqlite = sqlite.rename(sqlite.with_name(mcap.name))  # same bag name -> same per-frame query draws
    ros1 = tmp_path / "r" / f"{mcap.name}.bag"
    ros1.parent.mkdir()
    convert([mcap], ros1, "", 0, None, "file", None, None, [], ["/radar/points", "/lidar/points", "/tf_static"], [], [])
    caches = []
    for i, bag in enumerate((mcap, sqlite, ros1)):
        man = build_cache([bag], tmp_path / f"c{i}", progress=False, log=lambda m: None)
        assert man["bags"][0]["status"] == "ok", man["bags"][0]
        caches.append(RollsDataset(tmp_path / f"c{i}"))
    assert len(caches[0]) == len(caches[1]) == len(caches[2]) > 0
    for key in ("radar", "lidar", "queries", "query_labels", "height_map", "radar_mask"):
        for ds in caches[1:]:
            np.testing.assert_array_equal(caches[0].frame(0)[key], ds.frame(0)[key], err_msg=key)
    # the GT topic was not converted: the ROS 1 twin's GT comes from the LiDAR labels, with unknown (254) voxels
    assert 254 not in caches[0].frame(0)["occ_gt"] and 254 in caches[2].frame(0)["occ_gt"]
