"""Multi-scan training input: odometry in the cache, predecessors compensated into the current
frame with their age, K drawn per item, the age input of the model and its widened init_from."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from rolls_core import checkpoint
from rolls_core.config import from_dict
from rolls_core.data import LabelsConfig, build_cache
from rolls_core.data.cache import BagFrames
from rolls_core.data.dataset import AugmentConfig, RollsDataset
from rolls_core.data.temporal import TemporalConfig, stack_scans
from rolls_core.errors import RollsError
from rolls_core.labels.frame import frame_rng, label_frame
from rolls_core.model import ModelConfig, RollsNet
from rolls_core.sim import simulate_bag
from rolls_core.train import train
from rolls_core.train.state import init_weights
from simdata import small_config
from test_train import GRID, config, scan

DT_NS = 100_000_000  # 10 Hz radar


@pytest.fixture(scope="module")
def sim_cache(tmp_path_factory) -> Path:
    """4 frames of a simulated urban drive without moving objects, labelled by `rolls labels`."""
    root = tmp_path_factory.mktemp("temporal_sim")
    cfg = small_config("urban", frames=4)
    cfg.moving_objects = False
    simulate_bag(cfg, root / "bag", progress=False)
    lcfg = from_dict(LabelsConfig, {"queries": {"num_queries": 256}, "data": {"label_rays": 2048}})
    build_cache([root / "bag"], root / "cache", lcfg, progress=False, log=lambda m: None)
    return root / "cache"


def make_cache(root: Path, frames: dict[str, int], gap_after: int | None = None) -> Path:
    """A label cache of synthetic frames (test_train's wall scene, Doppler 0) with odometry: the
    robot stands still (identity poses, zero twist), radar stamps 0.1 s apart; ``gap_after``:
    the frames after that index come 1 s later."""
    cfg = from_dict(LabelsConfig, {"grid": GRID, "queries": {"num_queries": 64}, "cache": {"shard_frames": 3}})

    def reader(bag, stem, cfg):
        def gen():
            for i in range(frames[bag.name]):
                rng = frame_rng(0, stem, i)
                lidar, radar = scan(i, rng)
                radar[:, 4] = 0.0
                t = i * DT_NS + (10 * DT_NS if gap_after is not None and i > gap_after else 0)
                f = label_frame(radar, lidar, np.zeros(3), cfg, rng, f"{stem}:{i}", (t, t))
                f["odom_pose"], f["odom_twist"] = np.eye(4), np.zeros(6)
                yield f
        return BagFrames(gen(), {"radar_scans": frames[bag.name],
                                 "extrinsic": {"T_grid_radar": np.eye(4).tolist()}})

    for name in frames:
        (root / name).write_bytes(b"synthetic")
    build_cache([root / n for n in frames], root / "cache", cfg, progress=False, log=lambda m: None, reader=reader)
    return root / "cache"


def test_cache_stores_the_odometry_of_each_frame(sim_cache):
    manifest = json.loads((sim_cache / "manifest.json").read_text())
    assert manifest["version"] == 3
    assert manifest["bags"][0]["odometry"]["frames"] == manifest["frames"]
    shard = sim_cache / "shards" / manifest["shards"][0]["name"]
    pose, twist = np.load(shard / "odom_pose.npy"), np.load(shard / "odom_twist.npy")
    stamps = np.load(shard / "stamps.npy")[:, 0]
    assert pose.shape == (manifest["frames"], 4, 4) and np.isfinite(pose).all()
    # the robot drives forward: the grid origin's travel between frames is its speed times the stamp step
    step = np.linalg.norm(np.diff(pose[:, :3, 3], axis=0), axis=1)
    speed = np.linalg.norm(twist[:, :3], axis=1)
    np.testing.assert_allclose(step, 0.5 * (speed[1:] + speed[:-1]) * np.diff(stamps) / 1e9, rtol=0.05)


def test_predecessor_lands_on_the_current_scene(sim_cache):
    ds = RollsDataset(sim_cache, temporal=TemporalConfig(k_max=5), temporal_eval=True)
    i = len(ds) - 1
    assert i == 4  # 13 Hz radar: five scans within 0.31 s
    radar = ds[i]["radar_points"].numpy()
    assert radar.shape[1] == 6
    ages = np.unique(radar[:, 5])
    np.testing.assert_allclose(ages, np.arange(5) / 13.0, atol=2e-3)
    tree = cKDTree(ds.frame(i)["lidar"][:, :3])  # the current scan's surfaces
    d_own = np.median(tree.query(radar[radar[:, 5] == 0, :3])[0])  # the current scan's own radar noise
    oldest = radar[radar[:, 5] == ages[-1], :3]
    d_moved = np.median(tree.query(oldest)[0])
    d_raw = np.median(tree.query(ds.frame(0)["radar"][:, :3])[0])  # the same scan, not compensated
    assert d_moved < 0.4 and d_moved < 1.1 * d_own and d_raw > 2 * d_moved
    # without odometry: the Doppler ego-velocity with constant velocity does about as well
    scans = [ds._scan(int(g)) for g in ds.indices]
    cv = stack_scans(scans, ds._mount[0], ds.temporal, False, np.random.default_rng(0))
    assert np.median(tree.query(cv[cv[:, 5] == cv[:, 5].max(), :3])[0]) < 1.1 * d_own


def test_k_draws_bag_start_and_age_column(tmp_path):
    cache = make_cache(tmp_path, {"a.mcap": 7, "b.mcap": 5}, gap_after=None)
    per_frame = {i: len(scan(i, frame_rng(0, "a", i))[1]) for i in range(7)}  # radar points of each frame
    ds = RollsDataset(cache, temporal=TemporalConfig(k_max=3), seed=0)
    seen = {}
    for _ in range(12):
        for i in range(len(ds)):
            ages = ds[i]["radar_points"][:, 5].numpy()
            k = len(np.unique(ages))
            seen.setdefault(i, set()).add(k)
            np.testing.assert_allclose(np.unique(ages), 0.1 * np.arange(k), atol=1e-6)
    assert seen[0] == {1} and seen[7] == {1}  # each bag's first frame has no predecessor
    assert seen[1] == {1, 2} and seen[3] == {1, 2, 3} and seen[8] == {1, 2}
    # validation: K fixed; a frame's predecessors keep all their points (static world, Doppler 0)
    val = RollsDataset(cache, temporal=TemporalConfig(k_max=3), temporal_eval=True)
    radar = val[4]["radar_points"].numpy()
    assert [int((radar[:, 5] == np.float32(a)).sum()) for a in (0.0, 0.1, 0.2)] == [per_frame[4], per_frame[3],
                                                                                      per_frame[2]]
    np.testing.assert_array_equal(radar[radar[:, 5] == 0, :5], val.frame(4)["radar"])


def test_stale_predecessors_and_moving_points_are_left_out(tmp_path):
    cache = make_cache(tmp_path, {"a.mcap": 6}, gap_after=2)  # frame 3 comes 1 s after frame 2
    val = RollsDataset(cache, temporal=TemporalConfig(k_max=3), temporal_eval=True)
    assert np.unique(val[3]["radar_points"][:, 5].numpy()).tolist() == [0.0]
    assert len(np.unique(val[5]["radar_points"][:, 5].numpy())) == 3
    # a predecessor's points moving at 2 m/s (the robot stands still) are left out, the current scan's kept
    prev, now = val._scan(1), val._scan(2)
    prev["radar"][:5, 4] = 2.0
    now["radar"][:5, 4] = 2.0
    out = stack_scans([prev, now], np.eye(4), val.temporal, True, np.random.default_rng(0))
    assert (out[:, 5] > 0).sum() == len(prev["radar"]) - 5 and (out[:, 5] == 0).sum() == len(now["radar"])


def test_k_max_1_is_the_single_scan_input(tmp_path):
    cache = make_cache(tmp_path, {"a.mcap": 5})
    aug = AugmentConfig(keep_min=0.3, power_offset_db=3, elevation_noise_deg=2)
    a = RollsDataset(cache, augment=aug, seed=3, resample_queries=True)
    b = RollsDataset(cache, augment=aug, seed=3, resample_queries=True, temporal=TemporalConfig(k_max=1))
    for i in range(len(a)):
        x, y = a[i], b[i]
        assert x.keys() == y.keys()
        for k in x:
            if isinstance(x[k], torch.Tensor):
                assert torch.equal(x[k], y[k]), k
    # augmentations carry the age column along
    c = RollsDataset(cache, augment=aug, seed=3, temporal=TemporalConfig(k_max=3))
    assert all(c[i]["radar_points"].shape[1] == 6 for i in range(len(c)))


def test_old_cache_refused_for_several_scans(tmp_path):
    cache = make_cache(tmp_path, {"a.mcap": 3})
    manifest = json.loads((cache / "manifest.json").read_text())
    manifest["version"] = 2
    (cache / "manifest.json").write_text(json.dumps(manifest))
    RollsDataset(cache, temporal=TemporalConfig(k_max=1))  # single scan: still fine
    with pytest.raises(RollsError, match="rebuild it with `rolls labels`"):
        RollsDataset(cache, temporal=TemporalConfig(k_max=2))


def test_widened_init_from_reproduces_the_single_scan_model(tmp_path):
    from rolls_core.grid import GridSpec

    grid = GridSpec(**{**GRID, "x_range": tuple(GRID["x_range"]), "y_range": tuple(GRID["y_range"]),
                       "z_range": tuple(GRID["z_range"])})
    small = dict(point_channels=(8,), pool_groups=(2, 2, 2), plane_channels=8, backbone_channels=(8, 16),
                 tpv_channels=8, occ_hidden=(16,))
    torch.manual_seed(0)
    single = RollsNet(ModelConfig(**small), grid).eval()
    path = checkpoint.save(tmp_path / "single.pt", single)
    wide = RollsNet(ModelConfig(**small, age_feature=True), grid)
    logs = []
    missing, unused = init_weights(wide, path, grid, log=logs.append)
    assert missing == [] and unused == [] and "widened from 8 to 9" in logs[0]
    assert torch.equal(wide.state_dict()["encoder.point_mlp.0.weight"][:, 8], torch.zeros(8))
    wide.eval()
    _, radar = scan(0, np.random.default_rng(0))
    pts = torch.from_numpy(radar)
    q = torch.rand(1, 50, 3) * torch.tensor([6.4, 6.4, 3.2]) + torch.tensor([0.0, -3.2, -1.6])
    bidx = torch.zeros(len(pts), dtype=torch.int64)
    with torch.no_grad():
        ref = single(pts, bidx, 1, q)["occ_logits"]
        aged = torch.cat([pts, torch.zeros(len(pts), 1)], 1)
        # equal up to float rounding: a 9-wide product may sum in another order than an 8-wide one
        same = lambda a: torch.allclose(a, ref, rtol=0.0, atol=1e-6)  # noqa: E731
        assert same(wide(aged, bidx, 1, q)["occ_logits"])
        assert same(wide(pts, bidx, 1, q)["occ_logits"])  # [P, 5]: age 0
        older = torch.cat([pts, torch.full((len(pts), 1), 0.3)], 1)
        wide.state_dict()["encoder.point_mlp.0.weight"][:, 8] = 1.0
        assert not same(wide(older, bidx, 1, q)["occ_logits"])  # the age does reach the network


def test_short_fine_tune_with_three_scans(tmp_path):
    cache = make_cache(tmp_path, {"a.mcap": 8})
    src = train(config(cache, "max_steps=1"), tmp_path / "src")
    cfg = config(cache, "max_steps=3", "data.temporal.k_max=3", "data.temporal.odom_dropout=0.5",
                 "model.age_feature=true", f"init_from={src.checkpoint}")
    run = train(cfg, tmp_path / "dst")
    rows = [r for r in run.history if r["kind"] == "train"]
    assert len(rows) == 3 and all(np.isfinite(r["loss"]) for r in rows)
    ck = checkpoint.load(run.checkpoint)
    assert ck.inference["temporal_k"] == 3 and ck.model_config.age_feature
    assert ck.training["temporal"] == {"k_max": 3, "odom_dropout": 0.5, "age_feature": True}
