"""Label cache -> Dataset -> collate: the training batch contract, augmentation consistency, splits."""
import numpy as np
import pytest
import torch

from rolls_core.data import AugmentConfig, LabelsConfig, RollsDataset, build_cache, collate, split_frames
from rolls_core.data.cache import BagFrames
from rolls_core.labels.frame import frame_rng, label_frame
from rolls_core.data.dataset import mirror_y, rotate_yaw
from rolls_core.errors import RollsError
from rolls_core.grid import GridSpec
from rolls_core.labels import height_map, radar_mask

GRID = {"x_range": [0, 12.8], "y_range": [-6.4, 6.4], "z_range": [-2, 2], "voxel_size": 0.4}


def small_cfg(**cache):
    from rolls_core.config import from_dict

    return from_dict(LabelsConfig, {"grid": GRID, "queries": {"num_queries": 256},
                                    "cache": {"shard_frames": 3, **cache}})


def synthetic_frames(stem, n, cfg, seed=0):
    """A wall at x = 8 m seen by the LiDAR at the origin, and a few radar points on it."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        y = rng.uniform(-5, 5, 2000)
        z = rng.uniform(-1.5, 1.5, 2000)
        lidar = np.stack([np.full_like(y, 8.0 + 0.1 * i), y, z, rng.uniform(0, 100, y.size), 0 * y], 1)
        radar = np.stack([np.full(20, 8.0), rng.uniform(-5, 5, 20), rng.uniform(-1, 1, 20),
                          rng.uniform(0, 30, 20), rng.uniform(-2, 2, 20)], 1)
        gt = np.array([[8.2, 0.2, 0.2, 2.0], [8.2, 0.2, -1.8, 1.0], [4.2, 2.2, -1.8, 1.0]])
        yield label_frame(radar, lidar, np.zeros(3), cfg, frame_rng(0, stem, i), f"{stem}:{i}", (i, i), gt)


def fake_reader(n_by_stem):
    def reader(bag, stem, cfg):
        return BagFrames(synthetic_frames(stem, n_by_stem[bag.name], cfg), {"radar_scans": n_by_stem[bag.name]})
    return reader


@pytest.fixture
def cache(tmp_path):
    bags = []
    for name in ("a.mcap", "b.mcap"):
        (tmp_path / name).write_bytes(b"x")
        bags.append(tmp_path / name)
    cfg = small_cfg()
    man = build_cache(bags, tmp_path / "cache", cfg, progress=False, log=lambda m: None,
                      reader=fake_reader({"a.mcap": 5, "b.mcap": 2}))
    return tmp_path / "cache", man


def test_batch_matches_the_contract(cache):
    path, man = cache
    assert man["frames"] == 7 and [s["frames"] for s in man["shards"]] == [3, 2, 2]
    ds = RollsDataset(path)
    assert len(ds) == 7 and ds.grid == GridSpec(**GRID)
    batch = collate([ds[0], ds[4], ds[6]])
    B, (X, Y, Z) = 3, ds.grid.shape
    assert batch["radar_points"].shape == (60, 5) and batch["radar_points"].dtype == torch.float32
    assert batch["radar_batch_idx"].tolist() == [0] * 20 + [1] * 20 + [2] * 20
    assert batch["lidar_points"].shape[1] == 5 and batch["lidar_batch_idx"].dtype == torch.int64
    assert batch["lidar_batch_idx"].shape[0] == batch["lidar_points"].shape[0]
    assert batch["queries"].shape == (B, 256, 3) and batch["query_labels"].shape == (B, 256)
    assert batch["query_labels"].dtype == torch.float32 and set(batch["query_labels"].unique().tolist()) == {0., 1.}
    assert batch["height_map"].shape == (B, X, Y) and batch["height_map"].dtype == torch.float32
    assert batch["height_valid"].dtype == torch.bool and batch["radar_mask"].dtype == torch.bool
    assert batch["lidar_origin"].shape == (B, 3)
    assert batch["frame_ids"] == ["a:0", "a:4", "b:1"]
    assert batch["occ_gt"].shape == (B, X, Y, Z) and batch["occ_gt"].dtype == torch.uint8
    # the wall at x = 8.0 + 0.1 i m sits in cell row 20 (frames 0..3) and holds heights <= 3.5 m above z_min
    hv = batch["height_valid"][0]
    assert hv[20].sum() > 20 and hv.sum() == hv[20].sum()
    assert float(batch["height_map"][0].max()) <= 3.5 and float(batch["height_map"][0][hv].min()) >= 0
    # GT: vehicle over ground in column (20, 16) -> BEV class 2 is its top non-ground voxel; ground-only column -> 1
    assert batch["bev_labels"][0, 20, 16] == 2 and batch["bev_labels"][0, 10, 21] == 1
    assert batch["occ_gt"][0, 20, 16, 5] == 2 and batch["occ_gt"][0, 20, 16, 0] == 1


def test_loader_with_workers_yields_full_batches(cache):
    path, _ = cache
    ds = RollsDataset(path, augment=AugmentConfig())
    loader = torch.utils.data.DataLoader(ds, batch_size=4, num_workers=2, collate_fn=collate, shuffle=True)
    sizes = [b["queries"].shape[0] for b in loader]
    assert sorted(sizes) == [3, 4]


def test_mirror_keeps_points_queries_and_maps_consistent(cache):
    path, _ = cache
    ds = RollsDataset(path)
    s = ds.frame(0)
    m = mirror_y(s)
    np.testing.assert_array_equal(m["radar"][:, 1], -s["radar"][:, 1])
    np.testing.assert_array_equal(m["radar"][:, 4], s["radar"][:, 4])  # Doppler is reflection-invariant
    hm, hv = height_map(m["lidar"], ds.grid)
    np.testing.assert_array_equal(hv, m["height_valid"])
    np.testing.assert_allclose(hm, m["height_map"], atol=2e-3)  # float16 LiDAR in the cache
    np.testing.assert_array_equal(radar_mask(m["radar"], ds.grid), m["radar_mask"])
    assert m["bev_labels"][20, 31 - 16] == 2  # cell j -> Y-1-j


def test_yaw_rotation_by_hand_and_fixed_query_count(cache):
    path, _ = cache
    ds = RollsDataset(path)
    s = ds.frame(0)
    r = rotate_yaw(s, np.pi / 2 * 0.1, ds.grid, np.random.default_rng(0))
    assert r["queries"].shape == s["queries"].shape and ds.grid.in_bounds(r["queries"]).all()
    # a point (8, 0) rotated by 9 degrees about the origin -> (8 cos 9, 8 sin 9)
    one = dict(s, radar=np.array([[8.0, 0.0, 0.0, 1.0, 0.5]], np.float32))
    rr = rotate_yaw(one, np.radians(9.0), ds.grid, np.random.default_rng(0))
    np.testing.assert_allclose(rr["radar"][0, :2], [8 * np.cos(np.radians(9)), 8 * np.sin(np.radians(9))], atol=1e-5)
    hm, hv = height_map(r["lidar"], ds.grid)
    np.testing.assert_array_equal(hv, r["height_valid"])


def test_augmented_sample_mask_holds_exactly_its_radar_points(cache):
    path, _ = cache
    ds = RollsDataset(path, augment=AugmentConfig(mirror_y_prob=1.0, yaw_max_deg=10, radar_dropout=0.5))
    s = ds[1]
    m = radar_mask(s["radar_points"].numpy(), ds.grid)
    np.testing.assert_array_equal(m, s["radar_mask"].numpy())
    assert s["radar_points"].shape[0] < 20


def test_mirror_needs_a_y_symmetric_grid(tmp_path):
    (tmp_path / "a.mcap").write_bytes(b"x")
    from rolls_core.config import from_dict

    cfg = from_dict(LabelsConfig, {"grid": dict(GRID, y_range=[-6.4, 3.2]), "queries": {"num_queries": 64}})
    build_cache([tmp_path / "a.mcap"], tmp_path / "c", cfg, progress=False, log=lambda m: None,
                reader=fake_reader({"a.mcap": 1}))
    with pytest.raises(RollsError, match="symmetric in y"):
        RollsDataset(tmp_path / "c", augment=AugmentConfig())
    RollsDataset(tmp_path / "c", augment=AugmentConfig(mirror_y_prob=0))


def test_splits_by_bag_and_by_frame(cache):
    path, _ = cache
    train, val = split_frames(path, val_fraction=0.5, by="bag")
    assert sorted(np.concatenate([train, val]).tolist()) == list(range(7))
    assert set(val.tolist()) in ({0, 1, 2, 3, 4}, {5, 6})  # whole bags
    train, val = split_frames(path, val_fraction=2 / 7, by="frame", seed=1)
    assert len(val) == 2 and len(train) == 5 and not set(train) & set(val)


def test_cache_is_reused_then_rebuilt_when_the_config_changes(cache, tmp_path):
    path, man = cache
    bags = [tmp_path / "a.mcap", tmp_path / "b.mcap"]
    calls = []

    def reader(bag, stem, cfg):
        calls.append(bag.name)
        return fake_reader({"a.mcap": 2, "b.mcap": 1})(bag, stem, cfg)

    again = build_cache(bags, path, small_cfg(), progress=False, log=lambda m: None, reader=reader)
    assert again["reused"] and calls == [] and again["frames"] == 7
    rebuilt = build_cache(bags, path, small_cfg(seed=5), progress=False, log=lambda m: None, reader=reader)
    assert not rebuilt["reused"] and calls == ["a.mcap", "b.mcap"] and rebuilt["frames"] == 3
    assert len(RollsDataset(path)) == 3
    assert not list(tmp_path.glob(".cache.*"))  # no temp or old directory left behind


def test_occupancy_gt_rule_by_hand():
    from rolls_core.data import occupancy_gt

    grid = GridSpec(x_range=(0, 2), y_range=(-1, 1), z_range=(0, 2), voxel_size=0.5)  # 4 x 4 x 4
    pts = np.array([[0.25, -0.75, 0.25, 1],   # column (0, 0): ground only -> 1
                    [1.25, 0.25, 0.25, 1],    # column (2, 2): ground, vehicle at k=1, pole at k=3 -> pole
                    [1.25, 0.25, 0.75, 3],
                    [1.25, 0.25, 1.75, 6],
                    [1.75, 0.75, 0.75, 0],    # occupied but unlabeled -> 255 in occ_gt and BEV
                    [9.0, 0.0, 0.0, 2]])      # outside the grid
    occ, bev = occupancy_gt(pts, grid)
    assert occ.shape == (4, 4, 4) and bev.shape == (4, 4)
    assert occ[0, 0, 0] == 1 and occ[2, 2, 1] == 3 and occ[2, 2, 3] == 6 and occ[3, 3, 1] == 255
    assert np.count_nonzero(occ) == 5
    expected = np.zeros((4, 4), np.uint8)
    expected[0, 0], expected[2, 2], expected[3, 3] = 1, 6, 255
    np.testing.assert_array_equal(bev, expected)


def test_rank_indices_split_evenly():
    from rolls_core.data import rank_indices

    idx = np.arange(10)
    shares = [rank_indices(idx, r, 3) for r in range(3)]
    assert [s.tolist() for s in shares] == [[0, 3, 6], [1, 4, 7], [2, 5, 8]]
    with pytest.raises(RollsError):
        rank_indices(idx, 3, 3)
