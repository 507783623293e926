"""Downstream heads (paper III.D): z-attention pooling, the dense occupancy features, losses,
metrics, checkpoints, and tiny bev_seg / occ_pred runs that overfit a few frames.

The label cache is built with the real ``rolls labels`` code (``build_cache`` + ``label_frame``)
from a synthetic scene with simulator-style ground truth: ground (class 1) everywhere, a wall
(2) ahead, a vehicle box (3) whose position changes per frame, a pole (6); radar on wall, car and pole.
"""
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from rolls_core import checkpoint
from rolls_core.config import from_dict
from rolls_core.data import LabelsConfig, build_cache
from rolls_core.data.cache import BagFrames
from rolls_core.labels.frame import frame_rng, label_frame
from rolls_core.errors import RollsError
from rolls_core.eval.downstream import downstream_metrics, evaluate_downstream, iou_from_confusion
from rolls_core.grid import GridSpec
from rolls_core.model import ModelConfig
from rolls_core.model.downstream import DownstreamConfig, RollsDownstreamNet, ZAttentionPool, build_net
from rolls_core.train import load_train_config, train
from rolls_core.train.objectives import BevSeg

REPO = Path(__file__).resolve().parents[1]
TEST_CONFIG = REPO / "params" / "train_stage1_test.yaml"
GRID_D = {"x_range": [0, 6.4], "y_range": [-3.2, 3.2], "z_range": [-1.6, 1.6], "voxel_size": 0.4}
GRID = GridSpec.from_dict(GRID_D)  # 16 x 16 x 8
SMALL = ModelConfig(point_channels=(8,), pool_groups=(2, 2, 2), plane_channels=8, backbone_channels=(8, 16),
                    tpv_channels=8, occ_hidden=(16,))


def scene(i: int, rng: np.random.Generator):
    """``(lidar [N, 5], radar [M, 5], gt [V, 4])`` of frame ``i``: voxel-centre ground truth with
    labels, a LiDAR scan of it, radar points on the wall, the car and the pole."""
    centres = GRID.voxel_centers()  # [16, 16, 8, 3]
    lab = np.zeros(GRID.shape, np.uint8)
    lab[:, :, 0] = 1  # ground: the bottom layer z in [-1.6, -1.2)
    wall_i = 12 + i % 3  # wall at x index 12..14
    lab[wall_i, :, 1:6] = 2
    car_j = 3 + 3 * (i % 3)  # car spans 3 x 3 cells, 2 layers high, moving in y
    lab[4:7, car_j:car_j + 3, 1:3] = 3
    lab[9, 13, 1:8] = 6  # a pole
    occ = np.argwhere(lab > 0)
    gt = np.c_[centres[occ[:, 0], occ[:, 1], occ[:, 2]], lab[occ[:, 0], occ[:, 1], occ[:, 2]]].astype(np.float32)
    # LiDAR: a few jittered points per occupied voxel; radar: the wall and car voxels
    pts = np.repeat(gt[:, :3], 3, axis=0) + rng.uniform(-0.15, 0.15, (3 * len(gt), 3)).astype(np.float32)
    lidar = np.c_[pts, rng.uniform(0, 100, (len(pts), 1)), np.zeros((len(pts), 1))].astype(np.float32)
    hot = gt[gt[:, 3] >= 2]
    radar = hot[rng.choice(len(hot), 40)][:, :3] + rng.normal(0, 0.05, (40, 3))
    radar = np.c_[radar, rng.uniform(5, 30, (40, 1)), rng.normal(0, 0.3, (40, 1))].astype(np.float32)
    return lidar, radar, gt


def make_gt_cache(root: Path, frames: int) -> Path:
    cfg = from_dict(LabelsConfig, {"grid": GRID_D, "queries": {"num_queries": 128}, "cache": {"shard_frames": 4}})

    def reader(bag, stem, cfg):
        def gen():
            for i in range(frames):
                rng = frame_rng(0, stem, i)
                lidar, radar, gt = scene(i, rng)
                yield label_frame(radar, lidar, np.zeros(3), cfg, rng, f"{stem}:{i}", (i, i), gt_points=gt)
        return BagFrames(gen(), {"radar_scans": frames})

    (root / "seq.mcap").write_bytes(b"synthetic")
    build_cache([root / "seq.mcap"], root / "cache", cfg, progress=False, log=lambda m: None, reader=reader)
    return root / "cache"


@pytest.fixture(scope="module")
def gt_cache(tmp_path_factory) -> Path:
    return make_gt_cache(tmp_path_factory.mktemp("downstream"), 3)


def small_config(cache: Path, objective: str, *overrides: str):
    model = ["model.point_channels=[8]", "model.pool_groups=[2, 2, 2]", "model.plane_channels=8",
             "model.backbone_channels=[8, 16]", "model.tpv_channels=8", "model.occ_hidden=[16]"]
    return load_train_config(TEST_CONFIG, [f"data.cache=[{cache}]", f"data.val_cache=[{cache}]",
                                           f"objective={objective}",
                                           "objective_options.head={unet_channels: [16, 16]}", *model, *overrides])


# ---- z-attention pooling ------------------------------------------------------------------------
def test_z_attention_weights_sum_to_one_per_pixel():
    torch.manual_seed(0)
    pool = ZAttentionPool(channels=6, layers=5, hidden=(4,))
    with torch.no_grad():
        pool.layer_bias.copy_(torch.randn(5))
    feats = torch.rand(2, 3, 5, 6, 7)  # [B, X, Z, H, Y]
    bev, w = pool(feats)
    assert w.shape == (2, 3, 5, 7) and bev.shape == (2, 3, 6, 7)
    assert torch.allclose(w.sum(dim=2), torch.ones(2, 3, 7), atol=1e-6)
    assert (w > 0).all()
    # the pooled feature is the weighted sum over z, pixel by pixel
    b, x, y = 1, 2, 4
    expect = sum(w[b, x, z, y] * feats[b, x, z, :, y] for z in range(5))
    assert torch.allclose(bev[b, x, :, y], expect, atol=1e-6)


def test_z_attention_by_hand():
    pool = ZAttentionPool(channels=2, layers=3, hidden=())
    feats = torch.tensor([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0]])[None, :, :, None]  # [1, Z=3, H=2, Y=1]
    with torch.no_grad():
        pool.mlp[0].weight.zero_(), pool.mlp[0].bias.zero_()
        bev, w = pool(feats)  # all scores 0: the mean over z
        assert torch.allclose(w[0, :, 0], torch.full((3,), 1 / 3))
        assert torch.allclose(bev[0, :, 0], torch.tensor([2.0, 20.0]))
        pool.layer_bias.copy_(torch.tensor([0.0, math.log(3.0), 0.0]))  # layer 1 weighs 3 : 1 : 1
        bev, w = pool(feats)
        assert torch.allclose(w[0, :, 0], torch.tensor([0.2, 0.6, 0.2]))
        assert torch.allclose(bev[0, :, 0], torch.tensor([2.0, 20.0]))  # symmetric: still the middle
        pool.mlp[0].weight.copy_(torch.tensor([[1.0, 0.0]]))  # score = first channel + bias
        pool.layer_bias.zero_()
        bev, w = pool(feats)
        e = torch.exp(torch.tensor([1.0, 2.0, 3.0]))
        assert torch.allclose(w[0, :, 0], e / e.sum())
        assert torch.allclose(bev[0, 0, 0], (e / e.sum() * torch.tensor([1.0, 2.0, 3.0])).sum())


def test_occupancy_features_are_the_occupancy_heads_hidden_layer():
    torch.manual_seed(1)
    net = build_net(SMALL, GRID, {"bev_seg": {}}).eval()
    pts = torch.from_numpy(scene(0, np.random.default_rng(0))[1])
    with torch.no_grad():
        out = net.encode(pts, torch.zeros(len(pts), dtype=torch.int64), 1)
        feats = net.occupancy_features(out["planes"])  # [1, X, Z, H, Y]
        centres = torch.from_numpy(GRID.voxel_centers().reshape(1, -1, 3))
        head = net.occ_head
        ref = torch.relu(head.first(head.fuse(out["planes"], net.normalize(centres))))  # sampled, [1, XYZ, H]
    X, Y, Z = GRID.shape
    assert torch.allclose(feats.permute(0, 1, 4, 2, 3).reshape(1, -1, 16), ref, atol=1e-5)


def test_output_shapes_and_frozen_backbone():
    torch.manual_seed(0)
    net = build_net(SMALL, GRID, {"bev_seg": {"unet_channels": [8]}, "occ_pred": {"score_hidden": []}})
    pts = torch.from_numpy(scene(1, np.random.default_rng(1))[1])
    bidx = torch.zeros(len(pts), dtype=torch.int64)
    out = net(pts, bidx, 2)  # frame 1 has no points
    assert out["bev_seg_logits"].shape == (2, 7, 16, 16)
    assert out["occ_pred_logits"].shape == (2, 7, 16, 16, 8)
    net.freeze_backbone()
    net.train()
    assert not net.encoder.training and not net.backbones.training and net.heads.training
    out = net(pts, bidx, 1)
    out["bev_seg_logits"].sum().backward()
    assert all(p.grad is None for n, p in net.named_parameters() if not n.startswith("heads."))
    assert net.heads["bev_seg"].unet.out.weight.grad is not None


def test_bev_stride_pools_every_sth_column_and_repeats_over_blocks():
    torch.manual_seed(0)
    net = build_net(SMALL, GRID, {"bev_seg": {"unet_channels": [8], "bev_stride": 3},
                                  "occ_pred": {"unet_channels": [8], "bev_stride": 3}}).eval()
    pts = torch.from_numpy(scene(0, np.random.default_rng(0))[1])
    with torch.no_grad():
        out = net(pts, torch.zeros(len(pts), dtype=torch.int64), 1)
        seg, occ = out["bev_seg_logits"][0], out["occ_pred_logits"][0]
        assert seg.shape == (7, 16, 16) and occ.shape == (7, 16, 16, 8)
        # 16 cells at stride 3: blocks 0..2, 3..5, ..., 15 (the last one cropped to one cell)
        assert torch.equal(seg[:, 3:6, 12:15], seg[:, 3:4, 12:13].expand(7, 3, 3))
        head = net.heads["bev_seg"]
        feats = net.occupancy_features(net.encode(pts, torch.zeros(len(pts), dtype=torch.int64), 1)["planes"])
        low = head.unet(head.pool(feats[:, ::3, :, :, ::3])[0].permute(0, 2, 1, 3))  # [1, 7, 6, 6]
        assert torch.equal(seg[:, 15, 15], low[0, :, 5, 5])
        assert not torch.equal(seg[:, 0, 0], seg[:, 3, 0])


def test_unknown_task_and_bad_head_config():
    with pytest.raises(RollsError, match="unknown task"):
        build_net(SMALL, GRID, {"lane_seg": {}})
    with pytest.raises(RollsError, match="num_classes"):
        build_net(SMALL, GRID, {"bev_seg": {"num_classes": 1}})


# ---- checkpoints ----------------------------------------------------------------------------------
def test_checkpoint_round_trip_keeps_the_head(tmp_path):
    torch.manual_seed(2)
    net = build_net(SMALL, GRID, {"bev_seg": DownstreamConfig(unet_channels=(8, 8))}).eval()
    path = checkpoint.save(tmp_path / "seg.pt", net, stage="bev_seg")
    ck = checkpoint.load(path)
    assert set(ck.heads) == {"bev_seg"} and ck.heads["bev_seg"].unet_channels == (8, 8)
    model = ck.build_model()
    assert isinstance(model, RollsDownstreamNet)
    pts = torch.from_numpy(scene(0, np.random.default_rng(0))[1])
    bidx = torch.zeros(len(pts), dtype=torch.int64)
    with torch.no_grad():
        assert torch.equal(net(pts, bidx, 1)["bev_seg_logits"], model(pts, bidx, 1)["bev_seg_logits"])
    card = checkpoint.model_card_markdown(ck)
    assert "bev_seg (7 classes)" in card
    assert ck.summary()["heads"]["bev_seg"]["unet_channels"] == [8, 8]
    # a plain stage-1 checkpoint has no heads and builds a plain RollsNet
    plain = checkpoint.load(checkpoint.save(tmp_path / "s1.pt", build_net(SMALL, GRID)))
    assert plain.heads == {} and not hasattr(plain.build_model(), "heads")


# ---- losses and metrics -------------------------------------------------------------------------
def test_metrics_from_confusion_by_hand():
    # rows truth, columns prediction; 3 classes (0 empty, 1 ground, 2 building)
    cm = np.array([[5, 1, 0],
                   [0, 3, 1],
                   [0, 0, 0]])
    iou = iou_from_confusion(cm)
    assert iou[0] == pytest.approx(5 / 6) and iou[1] == pytest.approx(3 / 5) and iou[2] == 0.0
    m = downstream_metrics(cm, geometry=(4.0, 1.0, 3.0))
    assert m["miou"] == pytest.approx((3 / 5 + 0.0) / 2)  # classes 1..K-1, empty left out
    assert m["accuracy"] == pytest.approx(8 / 10)
    assert m["geometry_iou"] == pytest.approx(0.5)
    assert math.isnan(m["vehicle_iou"])  # no class 3 at K = 3
    empty_class = downstream_metrics(np.diag([4, 2, 0, 0]))
    assert empty_class["iou_ground"] == 1.0 and math.isnan(empty_class["iou_building"])
    assert empty_class["miou"] == 1.0  # absent classes (NaN) do not enter the mean


def test_cross_entropy_ignores_unlabeled_and_weights_classes(gt_cache):
    cfg = small_config(gt_cache, "bev_seg", "objective_options.class_weights=[1, 3, 1, 1, 1, 1, 1]")
    obj = BevSeg(cfg, GRID, type("D", (), {"share": staticmethod(lambda n: torch.tensor(1.0))})())
    logits = torch.zeros(1, 7, 1, 3)
    logits[0, 1, 0, 0] = math.log(6.0)  # cell 0: p(class 1) = 6 / 12
    target = torch.tensor([[[1, 0, 255]]])
    ce, denom = obj.cross_entropy(logits, target)
    # cell 1 (all logits 0): p = 1/7. Weighted CE: (3 * -ln(6/12) + 1 * -ln(1/7)) / (3 + 1);
    # the 255 cell does not count
    assert denom.item() == 4.0
    assert (ce / denom).item() == pytest.approx((3 * math.log(2) + math.log(7)) / 4, rel=1e-6)
    batch = {"bev_labels": torch.tensor([[[1, 9, 255]]], dtype=torch.uint8)}
    assert obj.target(batch).tolist() == [[[1, 255, 255]]]  # ids >= K are not scored
    with pytest.raises(RollsError, match="ground truth"):
        obj.target({})
    with pytest.raises(RollsError, match="class_weights"):
        small_config(gt_cache, "bev_seg", "objective_options.class_weights=[1, 2]")


# ---- the loop ------------------------------------------------------------------------------------
@pytest.mark.parametrize("objective", ["bev_seg", "occ_pred"])
def test_tiny_run_overfits_a_few_frames(gt_cache, tmp_path, objective):
    # the pole is one BEV column of 256: weigh it up, or it is a rounding error of the mean CE
    cfg = small_config(gt_cache, objective, "batch_size=3", "epochs=60", "optim.lr=0.01", "log_every=5",
                       "objective_options.class_weights=[1, 1, 1, 2, 1, 1, 20]")
    res = train(cfg, tmp_path / "run")
    rows = [r for r in res.history if r["kind"] == "train"]
    # 7 classes, untrained: CE starts near ln 7 = 1.95
    assert 1.0 < rows[0]["ce"] < 3.0, rows[0]
    assert rows[-1]["ce"] < 0.25 * rows[0]["ce"], (rows[0]["ce"], rows[-1]["ce"])
    val = res.val  # the same 3 frames: every class of the scene is found
    assert val["miou"] > 0.8, val
    assert val["vehicle_iou"] > 0.8, val
    if objective == "occ_pred":
        assert val["geometry_iou"] > 0.8, val
    ck = checkpoint.load(res.checkpoint)
    assert set(ck.heads) == {objective} and ck.stage == objective
    # rolls eval's function scores the saved model like the loop's validation did
    from rolls_core.data.dataset import RollsDataset, collate

    ds = RollsDataset(gt_cache)
    scores = evaluate_downstream(ck.build_model(), [collate([ds[i] for i in range(len(ds))])])[objective]
    assert scores["frames"] == 3
    assert scores["miou"] == pytest.approx(val["miou"], abs=1e-9)


def test_init_from_and_frozen_backbone(gt_cache, tmp_path):
    s1 = load_train_config(TEST_CONFIG, [f"data.cache=[{gt_cache}]", "data.val_fraction=0.0", "epochs=1",
                                         "model.point_channels=[8]", "model.pool_groups=[2, 2, 2]",
                                         "model.plane_channels=8", "model.backbone_channels=[8, 16]",
                                         "model.tpv_channels=8", "model.occ_hidden=[16]", "batch_size=3"])
    stage1 = train(s1, tmp_path / "s1")
    cfg = small_config(gt_cache, "bev_seg", f"init_from={stage1.checkpoint}", "objective_options.freeze_backbone=true",
                       "epochs=2", "batch_size=3")
    res = train(cfg, tmp_path / "seg")
    before = checkpoint.load(stage1.checkpoint).state_dict
    after = res.model.state_dict()
    for k, v in before.items():  # weights and BatchNorm statistics of the backbone untouched
        assert torch.equal(v, after[k]), k
    torch.manual_seed(cfg.seed)  # the loop's initial weights: seeded, then built by the objective
    init = BevSeg(cfg, GRID, None).build_model().state_dict()
    assert not torch.equal(init["heads.bev_seg.unet.out.weight"], after["heads.bev_seg.unet.out.weight"])
    with pytest.raises(RollsError, match="trainable backbone"):
        small_config(gt_cache, "bev_seg", "objective_options.freeze_backbone=true", "objective_options.stage1_weight=1")


def test_stage1_weight_keeps_the_occupancy_loss(gt_cache, tmp_path):
    cfg = small_config(gt_cache, "occ_pred", "objective_options.stage1_weight=0.5", "epochs=1", "batch_size=3")
    res = train(cfg, tmp_path / "run")
    row = next(r for r in res.history if r["kind"] == "train")
    assert row["loss"] == pytest.approx(row["ce"] + 0.5 * row["stage1"], rel=1e-5)


def test_downstream_scores_frame_by_frame_by_hand():
    """A head whose U-Net always says 'vehicle': IoU of vehicle = |GT vehicle| / |scored cells|."""
    torch.manual_seed(0)
    net = build_net(SMALL, GRID, {"bev_seg": {"unet_channels": [8]}}).eval()
    with torch.no_grad():
        out = net.heads["bev_seg"].unet.out
        out.weight.zero_(), out.bias.zero_()
        out.bias[3] = 5.0
    from rolls_core.eval.downstream import DownstreamScores

    scores = DownstreamScores(net)
    bev = np.zeros(GRID.bev_shape, np.uint8)
    bev[:4] = 3  # 64 vehicle cells
    bev[4:6] = 255  # 32 unlabeled: not scored
    bev[6:8] = 9  # 32 with an id >= K: not scored
    scores.add_frame(np.zeros((0, 5), np.float32), bev_labels=bev)
    s = scores.summary()["bev_seg"]
    scored = 256 - 64
    assert s["frames"] == 1 and s["iou_vehicle"] == pytest.approx(64 / scored)
    assert s["iou_empty"] == 0.0 and math.isnan(s["iou_ground"])
    assert s["miou"] == pytest.approx(64 / scored)  # vehicle is the only semantic class present
    with pytest.raises(RollsError, match="occ_gt|bev_labels"):
        scores.add_frame(np.zeros((0, 5), np.float32))


def test_backbone_lr_scale_sets_the_backbone_groups_rate(gt_cache, tmp_path):
    cfg = small_config(gt_cache, "bev_seg", "objective_options.backbone_lr_scale=0.1", "optim.lr=2e-3",
                       "epochs=1", "batch_size=3", "data.val_fraction=0.0")
    res = train(cfg, tmp_path / "run")
    from rolls_core.train.state import load_training_state

    groups = load_training_state(res.checkpoint)["optimizer"]["param_groups"]
    assert [g["lr"] for g in groups] == pytest.approx([2e-4, 2e-3])  # backbone, head
    params = dict(res.model.named_parameters())
    n_head = sum(1 for n in params if n.startswith("heads."))
    assert [len(g["params"]) for g in groups] == [len(params) - n_head, n_head] and n_head > 0
    with pytest.raises(RollsError, match="backbone_lr_scale"):
        small_config(gt_cache, "bev_seg", "objective_options.backbone_lr_scale=0")


def test_feature_norm_makes_the_head_blind_to_the_feature_scale():
    """A pre-trained backbone's occupancy features are ~15x a fresh one's; with feature_norm
    (training mode: batch statistics) the head sees the same normalised input at either scale."""
    from rolls_core.model.downstream import DownstreamConfig, DownstreamHead

    torch.manual_seed(0)
    head = DownstreamHead("bev_seg", DownstreamConfig(unet_channels=(8,), feature_norm=True), 6, GRID)
    f = torch.rand(2, *GRID.shape[:1], GRID.shape[2], 6, GRID.shape[1])  # [B, X, Z, H, Y]
    a, b = head.normalize(f), head.normalize(15.0 * f + 3.0)
    assert torch.allclose(a, b, atol=1e-4)
    per_channel = a.transpose(0, 3).reshape(6, -1)
    assert torch.allclose(per_channel.mean(1), torch.zeros(6), atol=1e-5)
    assert torch.allclose(per_channel.std(1), torch.ones(6), atol=1e-3)
    plain = DownstreamHead("bev_seg", DownstreamConfig(unet_channels=(8,)), 6, GRID)
    assert plain.norm is None and plain.normalize(f) is f
