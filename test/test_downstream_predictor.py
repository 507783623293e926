"""Predictor with a BEV segmentation head: bev_seg of the grid's shape, fast == naive == the
training forward, occupancy untouched by the head, no head -> no bev_seg."""
import numpy as np
import pytest
import torch

from rolls_core import checkpoint
from rolls_core.grid import GridSpec
from rolls_core.inference import Predictor
from rolls_core.model import ModelConfig
from rolls_core.model.downstream import build_net

GRID = GridSpec(x_range=(0.0, 8.0), y_range=(-3.2, 3.2), z_range=(-2.0, 1.2), voxel_size=0.4)  # 20 x 16 x 8
SMALL = ModelConfig(point_channels=(16,), plane_channels=8, backbone_channels=(8, 16), tpv_channels=8,
                    occ_hidden=(16,))


def seg_net(seed=0, heads=None, cfg=SMALL, stride=1, norm=False):
    """A random-init model with a bev_seg head and non-trivial BatchNorm statistics."""
    torch.manual_seed(seed)
    seg_head = {"bev_seg": {"unet_channels": [8, 16], "bev_stride": stride, "feature_norm": norm}}
    net = build_net(cfg, GRID, heads if heads is not None else seg_head)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                m.running_mean.normal_(0, 0.5)
                m.running_var.uniform_(0.5, 2.0)
        if heads is None:
            net.heads["bev_seg"].pool.layer_bias.normal_()
        if net.occ_head.gate is not None:  # a gate that varies over the columns (it starts at 1)
            net.occ_head.gate.weight.normal_(0, 1.0)
            net.occ_head.gate.bias.normal_(0, 0.5)
    return net.eval()


def radar_points(n, seed):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(GRID.lower, GRID.upper, (n, 3))
    return np.c_[xyz, rng.normal(10, 5, n), rng.normal(0, 2, n)].astype(np.float32)


@pytest.mark.parametrize("cfg,stride,chunk,norm", [
    (SMALL, 1, 8192, False),
    (ModelConfig(**{**SMALL.__dict__, "occ_hidden": (16, 8), "plane_stride": 2}), 1, 8192, False),
    (SMALL, 2, 3 * 16 * 8, False),  # slabs of 3 x rows: the stride's rows fall at varying offsets in a slab
    (SMALL, 3, 4 * 16 * 8, False),  # 20 x 16 cells -> a 7 x 6 map, the last block cropped
    (SMALL, 2, 3 * 16 * 8, True),  # feature_norm: the BatchNorm1d (non-trivial statistics) on both paths
    (ModelConfig(**{**SMALL.__dict__, "fusion": "gated"}), 2, 3 * 16 * 8, False),  # the gate in the features
], ids=["one-hidden", "two-hidden-plane-stride2", "bev-stride2", "bev-stride3", "bev-stride2-feature-norm", "gated"])
def test_bev_seg_fast_equals_naive_equals_training_forward(tmp_path, cfg, stride, chunk, norm):
    net = seg_net(cfg=cfg, stride=stride, norm=norm)
    path = checkpoint.save(tmp_path / "seg.pt", net, stage="bev_seg")
    fast = Predictor.from_checkpoint(path, mode="fast", chunk_voxels=chunk)
    naive = Predictor.from_checkpoint(path, mode="naive")
    assert fast.has_bev_seg and naive.has_bev_seg
    for seed, n in ((0, 300), (1, 0)):
        pts = radar_points(n, seed)
        a, b = fast.predict(pts), naive.predict(pts)
        assert a.bev_seg.shape == GRID.bev_shape == (20, 16) and a.bev_seg.dtype == np.uint8
        with torch.no_grad():
            t = torch.from_numpy(pts)
            out = net.encode(t, torch.zeros(n, dtype=torch.int64), 1)
            feats = net.occupancy_features(out["planes"])  # [1, X, Z, H, Y]
            head = net.heads["bev_seg"]
            pooled, _ = head.pool(head.normalize(feats[:, ::stride, :, :, ::stride]))  # [1, X', H, Y']
            ref = net.heads["bev_seg"](feats)[0].argmax(0).numpy()
        # the fast loop's pooled BEV features are the training path's, cell by cell
        assert torch.allclose(fast._bev_feat.permute(0, 2, 1), pooled[0], atol=1e-5)
        assert pooled.std() > 0.01  # not a constant map: the check has teeth
        assert np.array_equal(b.bev_seg, ref)
        assert np.array_equal(a.bev_seg, ref)
        assert np.allclose(a.occupancy, b.occupancy, atol=1e-5)
        assert "bev_seg" in a.timings and a.timings["total"] >= a.timings["bev_seg"]


def test_head_leaves_occupancy_alone_and_no_head_means_no_bev_seg(tmp_path):
    net = seg_net(seed=3)
    with_head = checkpoint.save(tmp_path / "seg.pt", net)
    plain_net = build_net(SMALL, GRID).eval()
    plain_net.load_state_dict({k: v for k, v in net.state_dict().items() if not k.startswith("heads.")})
    plain = checkpoint.save(tmp_path / "plain.pt", plain_net)
    pts = radar_points(200, 5)
    a = Predictor.from_checkpoint(with_head).predict(pts)
    p = Predictor.from_checkpoint(plain)
    b = p.predict(pts)
    assert not p.has_bev_seg and b.bev_seg is None and "bev_seg" not in b.timings
    assert np.array_equal(a.occupancy, b.occupancy) and np.array_equal(a.obstacle_grid, b.obstacle_grid)


def test_occ_pred_only_model_has_no_bev_seg(tmp_path):
    path = checkpoint.save(tmp_path / "occ.pt", seg_net(heads={"occ_pred": {"unet_channels": [8]}}))
    pred = Predictor.from_checkpoint(path)
    assert not pred.has_bev_seg and pred.predict(radar_points(50, 0)).bev_seg is None


@pytest.mark.parametrize("mode", ["fast", "naive"])
def test_deferred_bev_seg_equals_the_inline_one(tmp_path, mode):
    """predict(points, bev_seg=False) then finish_bev_seg() gives what predict(points) gives (the
    node publishes the OccupancyGrid in between); nothing pending -> None."""
    path = checkpoint.save(tmp_path / "seg.pt", seg_net(stride=2), stage="bev_seg")
    pred = Predictor.from_checkpoint(path, mode=mode, chunk_voxels=3 * 16 * 8)
    for seed in (0, 1):
        pts = radar_points(250, seed)
        inline = pred.predict(pts)
        deferred = pred.predict(pts, bev_seg=False)
        assert deferred.bev_seg is None and "bev_seg" not in deferred.timings
        np.testing.assert_array_equal(deferred.occupancy, inline.occupancy)
        seg = pred.finish_bev_seg()
        np.testing.assert_array_equal(seg, inline.bev_seg)
        assert len(np.unique(seg)) > 1  # not a constant map: the check has teeth
        assert pred.finish_bev_seg() is None
    pred.predict(radar_points(10, 3))  # an inline call leaves nothing pending
    assert pred.finish_bev_seg() is None
