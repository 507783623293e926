"""RollsNet shapes, the exact plane-projection algebra, the stage-1 losses, and a tiny overfit."""
import pytest
import torch

from rolls_core.config import from_dict
from rolls_core.errors import RollsError
from rolls_core.grid import GridSpec
from rolls_core.model import ModelConfig, RollsNet, masked_height_mse, stage1_losses, weighted_loss

# odd sizes everywhere: 13 x 11 x 7 voxels
ODD = GridSpec(x_range=(0.0, 5.2), y_range=(-2.2, 2.2), z_range=(-1.0, 1.8), voxel_size=0.4)
SMALL = ModelConfig(point_channels=(16, 16), plane_channels=8, backbone_channels=(8, 16, 16), tpv_channels=8,
                    occ_hidden=(16,))


def random_points(grid, n, gen, margin=0.0):
    lo, hi = torch.from_numpy(grid.lower - margin), torch.from_numpy(grid.upper + margin)
    xyz = lo + (hi - lo) * torch.rand(n, 3, generator=gen, dtype=torch.float64)
    feats = torch.randn(n, 2, generator=gen, dtype=torch.float64) * torch.tensor([10.0, 3.0], dtype=torch.float64)
    return torch.cat([xyz, feats], 1).float()


def test_shapes_on_odd_grid_and_empty_frame():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    net = RollsNet(SMALL, ODD)
    pts = random_points(ODD, 50, gen)
    bidx = torch.zeros(50, dtype=torch.int64)  # frame 1 of 2 gets no points at all
    q = random_points(ODD, 2 * 9, gen)[:, :3].view(2, 9, 3)
    out = net(pts, bidx, 2, q)
    assert out["height1"].shape == (2, 13, 11) and out["height2"].shape == (2, 13, 11)
    assert out["occ_logits"].shape == (2, 9)
    assert out["planes"]["bev"].shape == (2, 8, 13, 11)
    assert out["planes"]["fv"].shape == (2, 8, 11, 7)
    assert out["planes"]["sv"].shape == (2, 8, 13, 7)
    assert out["enc_planes"]["bev"].shape == (2, 8, 13, 11)
    assert all(torch.isfinite(v).all() for k, v in out.items() if torch.is_tensor(v))
    # no points at all in the batch
    out0 = net(torch.zeros(0, 5), torch.zeros(0, dtype=torch.int64), 2, q)
    assert out0["occ_logits"].shape == (2, 9) and torch.isfinite(out0["occ_logits"]).all()
    assert (out0["height1"] >= 0).all()  # ReLU heads: heights above the floor


def test_points_outside_grid_are_dropped():
    gen = torch.Generator().manual_seed(2)
    net = RollsNet(SMALL, ODD).eval()
    inside = random_points(ODD, 40, gen)
    outside = inside.clone()
    outside[:, 2] += 10.0  # far above the grid
    nan = torch.full((3, 5), float("nan"))
    q = random_points(ODD, 12, gen)[:, :3].view(1, 12, 3)
    with torch.no_grad():
        a = net(inside, torch.zeros(40, dtype=torch.int64), 1, q)["occ_logits"]
        both = torch.cat([inside, outside, nan])
        b = net(both, torch.zeros(83, dtype=torch.int64), 1, q)["occ_logits"]
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_upper_grid_edge_is_exclusive():
    net = RollsNet(SMALL, ODD).eval()
    edge = torch.tensor([[5.2001, 0.0, 0.0, 1.0, 0.0], [0.0, 2.2001, 0.0, 1.0, 0.0]])  # just past x_max, y_max
    assert not ODD.in_bounds(edge.numpy()).any()
    with torch.no_grad():
        e = net.encoder(edge, torch.zeros(2, dtype=torch.int64), 1)
        z = net.encoder(torch.zeros(0, 5), torch.zeros(0, dtype=torch.int64), 1)
    torch.testing.assert_close(e["bev"], z["bev"], rtol=0, atol=0)
    # float32 5.2 is 5.19999981: inside, in the last voxel, as GridSpec says
    last = torch.tensor([[5.2, 0.0, 0.0, 1.0, 0.0]])
    assert ODD.point_to_index(last.numpy()).tolist() == [[12, 5, 2]]
    with torch.no_grad():
        _, idx, _ = net.encoder.point_features(last, torch.zeros(1, dtype=torch.int64))
    assert idx.tolist() == [[12, 5, 2]]


@pytest.mark.parametrize("stride", [1, 2])
def test_plane_projected_first_layer_equals_per_voxel_sampling(stride):
    grid = GridSpec(x_range=(0.0, 6.4), y_range=(-2.4, 2.4), z_range=(-1.0, 1.8), voxel_size=0.4)  # 16 x 12 x 7
    torch.manual_seed(3)
    net = RollsNet(ModelConfig(**{**SMALL.__dict__, "plane_stride": stride, "occ_hidden": (16, 8)}), grid).eval()
    with torch.no_grad():
        net.occ_head.plane_logits.normal_()  # unequal fusion weights
    gen = torch.Generator().manual_seed(4)
    pts = random_points(grid, 60, gen)
    centres = torch.from_numpy(grid.voxel_centers()).view(1, -1, 3)
    with torch.no_grad():
        out = net(pts, torch.zeros(60, dtype=torch.int64), 1, centres)
        naive = out["occ_logits"].view(1, *grid.shape)
        fast = net.dense_logits(out["planes"])
    assert out["planes"]["bev"].shape[-2:] == (16 // stride, 12 // stride)
    assert fast.shape == (1, 16, 12, 7)
    assert (fast - naive).abs().max() <= 1e-5


def test_plane_stride_must_divide_grid():
    with pytest.raises(RollsError, match="plane_stride"):
        RollsNet(ModelConfig(**{**SMALL.__dict__, "plane_stride": 2}), ODD)


def test_model_config_validation_and_yaml_lists():
    cfg = from_dict(ModelConfig, {"point_channels": [8, 8], "input_key": "lidar"})
    assert cfg.point_channels == (8, 8) and cfg.input_key == "lidar"
    with pytest.raises(RollsError, match="input_key"):
        from_dict(ModelConfig, {"input_key": "camera"})
    with pytest.raises(RollsError, match="occ_hidden"):
        ModelConfig(occ_hidden=())


def test_masked_height_mse_by_hand():
    pred = torch.tensor([[[1.0, 2.0], [5.0, 7.0]]])
    target = torch.zeros(1, 2, 2)
    mask = torch.tensor([[[True, True], [False, False]]])
    assert masked_height_mse(pred, target, mask).item() == pytest.approx((1 + 4) / 2)
    # empty mask: exactly 0, finite gradient
    p = pred.clone().requires_grad_(True)
    loss = masked_height_mse(p, target, torch.zeros_like(mask))
    loss.backward()
    assert loss.item() == 0.0 and torch.isfinite(p.grad).all()


def _batch(grid, B, Q, gen):
    X, Y, _ = grid.shape
    return {
        "radar_points": random_points(grid, 30, gen), "radar_batch_idx": torch.randint(0, B, (30,), generator=gen),
        "lidar_points": random_points(grid, 80, gen), "lidar_batch_idx": torch.randint(0, B, (80,), generator=gen),
        "queries": random_points(grid, B * Q, gen)[:, :3].view(B, Q, 3),
        "query_labels": (torch.rand(B, Q, generator=gen) > 0.5).float(),
        "height_map": 3 * torch.rand(B, X, Y, generator=gen),
        "height_valid": torch.rand(B, X, Y, generator=gen) > 0.3,
        "radar_mask": torch.rand(B, X, Y, generator=gen) > 0.5,
    }


def test_height_loss_ignores_cells_without_radar():
    gen = torch.Generator().manual_seed(5)
    torch.manual_seed(5)
    net = RollsNet(SMALL, ODD).eval()
    batch = _batch(ODD, 2, 16, gen)
    with torch.no_grad():
        out = net.forward_batch(batch)
        mask = batch["radar_mask"] & batch["height_valid"]
        weights = {"height1": 1.0, "height2": 0.5, "occ": 2.0}
        a = stage1_losses(out, batch, mask)
        a["loss"] = weighted_loss(a, weights)
        # change the targets (and the predictions) wherever the mask is off
        off = ~(batch["radar_mask"] & batch["height_valid"])
        batch2 = dict(batch, height_map=torch.where(off, batch["height_map"] + 100.0, batch["height_map"]))
        out2 = dict(out, height1=torch.where(off, out["height1"] - 50.0, out["height1"]))
        b = stage1_losses(out2, batch2, mask)
        b["loss"] = weighted_loss(b, weights)
    for k in ("loss", "height1", "height2", "occ"):
        assert a[k].item() == b[k].item()
    # the weighted total is what it says
    assert a["loss"].item() == pytest.approx(a["height1"].item() + 0.5 * a["height2"].item() + 2.0 * a["occ"].item())
    # and a masked-in cell does change it
    on = (~off).nonzero()[0]
    batch3 = dict(batch, height_map=batch["height_map"].clone())
    batch3["height_map"][tuple(on)] += 1.0
    with torch.no_grad():
        assert stage1_losses(out, batch3, mask)["height1"].item() != a["height1"].item()


def test_teacher_reads_lidar_points():
    gen = torch.Generator().manual_seed(6)
    net = RollsNet(ModelConfig(**{**SMALL.__dict__, "input_key": "lidar"}), ODD).eval()
    batch = _batch(ODD, 2, 8, gen)
    with torch.no_grad():
        a = net.forward_batch(batch)["occ_logits"]
        b = net(batch["lidar_points"], batch["lidar_batch_idx"], 2, batch["queries"])["occ_logits"]
        losses = stage1_losses(net.forward_batch(batch), batch, batch["height_valid"])
    torch.testing.assert_close(a, b)
    assert all(torch.isfinite(v) for v in losses.values())
    with pytest.raises(RollsError, match="lidar_points"):
        net.forward_batch({k: v for k, v in batch.items() if k != "lidar_points"})


def test_tiny_run_overfits_a_few_frames():
    """4 synthetic frames: a wall of radar points at x = 2.2 m; queries on the wall are
    occupied, queries in front of it empty. 60 AdamW steps halve the query loss."""
    grid = GridSpec(x_range=(0.0, 4.0), y_range=(-1.6, 1.6), z_range=(-0.8, 0.8), voxel_size=0.2)  # 20 x 16 x 8
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(7)
    B, Q = 4, 64
    X, Y, _ = grid.shape
    wall_x = torch.tensor([1.4, 2.2, 3.0, 1.8])  # one wall per frame
    pts, bidx, queries, labels = [], [], [], []
    for b in range(B):
        yz = torch.rand(40, 2, generator=gen) * torch.tensor([3.0, 1.4]) - torch.tensor([1.5, 0.7])
        pts.append(torch.cat([torch.full((40, 1), wall_x[b].item()), yz, torch.ones(40, 1) * 10, torch.zeros(40, 1)], 1))
        bidx.append(torch.full((40,), b))
        qyz = torch.rand(Q, 2, generator=gen) * torch.tensor([3.0, 1.4]) - torch.tensor([1.5, 0.7])
        occ = torch.arange(Q) % 2 == 0
        qx = torch.where(occ, wall_x[b] + 0.05, wall_x[b] - 0.8 * torch.rand(Q, generator=gen) - 0.2)
        queries.append(torch.cat([qx[:, None], qyz], 1))
        labels.append(occ.float())
    batch = {"radar_points": torch.cat(pts), "radar_batch_idx": torch.cat(bidx), "queries": torch.stack(queries),
             "query_labels": torch.stack(labels), "height_map": torch.ones(B, X, Y),
             "height_valid": torch.ones(B, X, Y, dtype=torch.bool), "radar_mask": torch.ones(B, X, Y, dtype=torch.bool)}
    net = RollsNet(SMALL, grid)
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3, weight_decay=0.01)
    first = None
    mask = batch["radar_mask"] & batch["height_valid"]
    weights = {"height1": 1.0, "height2": 1.0, "occ": 1.0}
    for _ in range(60):
        losses = stage1_losses(net.forward_batch(batch), batch, mask)
        first = losses["occ"].item() if first is None else first
        opt.zero_grad()
        weighted_loss(losses, weights).backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        final = stage1_losses(net.forward_batch(batch), batch, mask)
    assert final["occ"].item() < 0.5 * first
    assert final["height1"].item() < 0.1  # target height 1 m everywhere, bias starts at 1 m
