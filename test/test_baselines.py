"""The ALSO / UnO baselines: UnO ray samples by hand, the voxel network's exact dense path,
training through the one loop, checkpoint round trip into the eval path."""
import numpy as np
import pytest
import torch

from rolls_core import checkpoint
from rolls_core.errors import RollsError
from rolls_core.grid import GridSpec
from rolls_core.labels.rays import RayConfig, ray_samples
from rolls_core.model import ModelConfig
from rolls_core.model.voxel_net import VoxelNetConfig, VoxelOccNet, load_baseline, occupancy_grid
from rolls_core.train import load_train_config, train
from test_train import GRID, make_cache

SMALL_NET = ["objective_options.network.point_channels=[8]", "objective_options.network.backbone_channels=[8,16]",
             "objective_options.network.bev_channels=8", "objective_options.network.feature_channels=8",
             "objective_options.network.decoder_hidden=[16]"]
COMMON = ["batch_size=2", "num_workers=0", "device=cpu", "threads=1", "progress=false", "data.augment=null",
          "log_every=1", "data.val_fraction=0.2"]


def test_uno_ray_samples_by_hand():
    """One return straight ahead at 10 m: free samples on the ray in [0.5, 9.9), occupied in (10, 10.3]."""
    grid = GridSpec()
    cfg = RayConfig(num_samples=4000, occupied_fraction=0.25, occupied_depth=0.3, free_margin=0.1, min_range=0.5)
    s, lab = ray_samples(np.array([[10.0, 0.0, 0.0]]), np.zeros(3), np.random.default_rng(0), cfg, grid)
    assert s.shape == (4000, 3) and lab.shape == (4000,) and s.dtype == np.float32
    assert lab.sum() == 1000  # 25 % occupied, listed first
    occ, free = s[lab == 1], s[lab == 0]
    np.testing.assert_allclose(s[:, 1:], 0.0, atol=1e-6)  # all on the ray y = z = 0
    assert occ[:, 0].min() > 10.0 and occ[:, 0].max() <= 10.3 + 1e-5
    assert free[:, 0].min() >= 0.5 - 1e-6 and free[:, 0].max() < 9.9
    # uniform: mean depth of the free samples is (0.5 + 9.9) / 2, of the occupied 10 + 0.3 / 2
    assert abs(free[:, 0].mean() - 5.2) < 0.15 and abs(occ[:, 0].mean() - 10.15) < 0.01


def test_ray_samples_oblique_ray_from_an_offset_origin_and_errors():
    grid = GridSpec()
    origin = np.array([1.0, 2.0, 0.5])
    p = origin + 8.0 * np.array([0.6, 0.8, 0.0])  # a return 8 m away along (0.6, 0.8, 0)
    s, lab = ray_samples(p[None], origin, np.random.default_rng(1), RayConfig(num_samples=200), grid)
    t = (s - origin) @ np.array([0.6, 0.8, 0.0])
    np.testing.assert_allclose(np.linalg.norm(s - origin, axis=1), t, rtol=1e-5)  # on the ray
    assert (t[lab == 1] > 8.0).all() and (t[lab == 1] <= 8.3 + 1e-4).all() and (t[lab == 0] < 7.9).all()
    with pytest.raises(RollsError, match="no LiDAR return inside the grid"):
        ray_samples(np.array([[0.3, 0.0, 0.0], [80.0, 0.0, 0.0]]), np.zeros(3), np.random.default_rng(0),
                    RayConfig(), grid)
    with pytest.raises(RollsError, match=r"\[N, >=3\]"):
        ray_samples(np.zeros((4, 2)), np.zeros(3), np.random.default_rng(0))


def test_voxel_network_dense_path_equals_queries_at_voxel_centres():
    grid = GridSpec.from_dict(GRID)
    torch.manual_seed(0)
    net = VoxelOccNet(ModelConfig(), VoxelNetConfig(point_channels=(8,), bev_channels=8, backbone_channels=(8, 16),
                                                    feature_channels=8, decoder_hidden=(16,)), grid).eval()
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform(grid.lower, grid.upper, (300, 3)), rng.uniform(0, 30, (300, 2))], 1)
    pts = torch.from_numpy(pts.astype(np.float32))
    with torch.no_grad():
        bev = net.encode(pts, torch.zeros(300, dtype=torch.int64), 1)
        dense = net.dense_logits(bev)[0]
        centres = torch.from_numpy(grid.voxel_centers().reshape(1, -1, 3))
        sampled = net.decode(bev, centres)[0].view(grid.shape)
    assert dense.shape == grid.shape
    torch.testing.assert_close(dense, sampled, atol=1e-5, rtol=1e-5)
    # the encoder sees its input: moving the points changes the BEV feature
    with torch.no_grad():
        other = net.encode(pts + torch.tensor([0.8, 0, 0, 0, 0]), torch.zeros(300, dtype=torch.int64), 1)
    assert not torch.allclose(bev, other)


@pytest.mark.parametrize("config", ["also_r", "uno_l"])
def test_baselines_train_and_load_for_eval(tmp_path, config):
    """Each baseline config trains in the one loop (loss falls), its checkpoint records the
    stage, and the eval path rebuilds the network from it and gives the same occupancy."""
    cache = make_cache(tmp_path, {"seq.mcap": 12})
    cfg = load_train_config(f"params/train_{config}.yaml", [f"data.cache=[{cache}]", *COMMON, *SMALL_NET,
                                                              "epochs=4", "optim.lr=0.01"])
    res = train(cfg, tmp_path / "run")
    rows = [r for r in res.history if r["kind"] == "train"]
    first, last = np.mean([r["loss"] for r in rows[:4]]), np.mean([r["loss"] for r in rows[-4:]])
    assert last < 0.8 * first, (first, last)
    assert 0.0 <= res.val["query_acc"] <= 1.0 and res.val["loss"] == res.val["occ"]
    ckpt = checkpoint.load(tmp_path / "run" / "last.pt")
    assert ckpt.stage == config.split("_")[0]
    assert ckpt.model_config.input_key == ("lidar" if config.endswith("_l") else "radar")
    model = load_baseline(ckpt)
    assert model.arch.backbone_channels == (8, 16)
    pts = np.array([[3.0, 0.0, 0.0, 20.0, 0.0], [3.0, 1.0, 0.4, 20.0, 0.0]], np.float32)
    occ = occupancy_grid(model, pts)
    assert occ.shape == GridSpec.from_dict(GRID).shape and occ.dtype == np.float32
    assert 0.0 <= occ.min() and occ.max() <= 1.0
    res.model.eval()
    with torch.no_grad():
        bev = res.model.encode(torch.from_numpy(pts), torch.zeros(2, dtype=torch.int64), 1)
        ref = torch.sigmoid(res.model.dense_logits(bev))[0].numpy()
    np.testing.assert_allclose(occ, ref, atol=1e-6)
    with pytest.raises(RollsError, match="not a voxel baseline"):
        ckpt.stage = "stage1"
        load_baseline(ckpt)
