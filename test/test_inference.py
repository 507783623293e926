"""Predictor: fast == naive, the obstacle band on hand-made occupancy, the field of view by hand."""
import math

import numpy as np
import pytest
import torch

from rolls_core import checkpoint
from rolls_core.errors import RollsError
from rolls_core.grid import GridSpec
from rolls_core.inference import (DEFAULT_RADAR_MOUNT, FovConfig, ObstacleConfig, OccupancyResult, Predictor,
                                  obstacle_band, visible_cells)
from rolls_core.model import ModelConfig, RollsNet

PAPER = GridSpec()  # the ground-aligned base frame: z [-0.2, 5.8)
# the legacy sensor frame (z = 0 at the LiDAR, z [-3, 3)): the per-frame ground estimate is on
LEGACY = GridSpec(z_range=(-3.0, 3.0), frame_id="lidar", ground_aligned=False)
SMALL_GRID = GridSpec(x_range=(0.0, 8.0), y_range=(-3.2, 3.2), z_range=(-2.0, 1.2), voxel_size=0.4)  # 20 x 16 x 8
SMALL = ModelConfig(point_channels=(16, 16), plane_channels=8, backbone_channels=(8, 16), tpv_channels=8,
                    occ_hidden=(16,))


def random_checkpoint(tmp_path, grid=SMALL_GRID, cfg=SMALL, name="m.pt", seed=0):
    """A random-init model with non-trivial BatchNorm statistics and fusion weights, saved."""
    torch.manual_seed(seed)
    net = RollsNet(cfg, grid)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0, 0.2)
        net.occ_head.plane_logits.normal_()
        for m in net.occ_head.modules():  # larger weights: probabilities spread over (0, 1)
            if isinstance(m, torch.nn.Linear):
                m.weight.mul_(4.0)
        if net.occ_head.gate is not None:  # a gate that varies over the columns (it starts at 1)
            net.occ_head.gate.weight.normal_(0, 1.0)
            net.occ_head.gate.bias.normal_(0, 0.5)
        if net.evidence is not None:  # evidence weights that move the logits (they start at 0)
            net.evidence.weight.normal_(0, 1.0)
    return checkpoint.save(tmp_path / name, net.eval())


def radar_points(grid, n, seed):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(grid.lower, grid.upper, (n, 3))
    return np.c_[xyz, rng.normal(10, 5, n), rng.normal(0, 2, n)].astype(np.float32)


@pytest.mark.parametrize("cfg", [SMALL, ModelConfig(**{**SMALL.__dict__, "occ_hidden": (16, 8), "plane_stride": 2}),
                                 ModelConfig(**{**SMALL.__dict__, "fusion": "gated"}),
                                 ModelConfig(**{**SMALL.__dict__, "fusion": "gated", "plane_stride": 2}),
                                 ModelConfig(**{**SMALL.__dict__, "evidence_reach": 2})],
                         ids=["one-hidden", "two-hidden-stride2", "gated", "gated-stride2", "evidence"])
def test_fast_equals_naive(tmp_path, cfg):
    path = random_checkpoint(tmp_path, cfg=cfg)
    # 3 x-rows per slab: a ragged last slab; the height head's map compared too
    fast = Predictor.from_checkpoint(path, mode="fast", chunk_voxels=3 * 16 * 8, height_source="head")
    naive = Predictor.from_checkpoint(path, mode="naive", height_source="head")
    for n in (0, 1, 200):
        pts = radar_points(SMALL_GRID, n, seed=n)
        a, b = fast.predict(pts), naive.predict(pts)
        assert np.abs(a.occupancy - b.occupancy).max() <= 1e-5
        np.testing.assert_allclose(a.height_map, b.height_map, atol=1e-5)
        # the comparison is not vacuous: the probabilities vary over the grid
        assert a.occupancy.std() > 0.01


def test_a_gated_fusion_starts_as_the_sum_and_its_gate_acts_per_column(tmp_path):
    torch.manual_seed(0)
    plain = RollsNet(SMALL, SMALL_GRID).eval()
    gated = RollsNet(ModelConfig(**{**SMALL.__dict__, "fusion": "gated"}), SMALL_GRID).eval()
    missing, unexpected = gated.load_state_dict(plain.state_dict(), strict=False)
    assert sorted(missing) == ["occ_head.gate.bias", "occ_head.gate.weight"] and not unexpected
    pts = torch.from_numpy(radar_points(SMALL_GRID, 150, 1))
    with torch.no_grad():
        a, b = plain.encode(pts, torch.zeros(150, dtype=torch.int64), 1), gated.encode(pts, torch.zeros(150, dtype=torch.int64), 1)
        # G = 2 sigmoid(0) = 1: the same function, dense and at queries
        assert torch.allclose(gated.dense_logits(b["planes"]), plain.dense_logits(a["planes"]), atol=1e-6)
        q = torch.rand(1, 40, 3) * torch.tensor(SMALL_GRID.upper - SMALL_GRID.lower) + torch.tensor(SMALL_GRID.lower)
        qn = gated.normalize(q.float())
        assert torch.allclose(gated.occ_head(b["planes"], qn), plain.occ_head(a["planes"], qn), atol=1e-6)
        # a gate of 0 (bias -inf) leaves only the BEV term: every voxel of a column gets the same
        # first-layer input from the planes, so the logits no longer vary along z
        gated.occ_head.gate.bias.fill_(-1e4)
        dense = gated.dense_logits(b["planes"])[0]  # [X, Y, Z]
        assert torch.allclose(dense, dense[:, :, :1].expand_as(dense), atol=1e-6)
        assert dense.std() > 0  # ... but still over x and y
    with pytest.raises(RollsError, match="fusion"):
        ModelConfig(fusion="product")


def test_the_radar_evidence_term_by_hand(tmp_path):
    """``evidence_reach``: a return adds (a_d + b_d x) log(1 + n) to the logits of its voxel's
    column, d voxels below it; zero weights are the network without the term; dense and query
    logits agree; the onnxruntime backend refuses it; its weights get gradients."""
    torch.manual_seed(0)
    cfg = ModelConfig(**{**SMALL.__dict__, "evidence_reach": 2})
    plain, ev = RollsNet(SMALL, SMALL_GRID).eval(), RollsNet(cfg, SMALL_GRID).eval()
    missing, unexpected = ev.load_state_dict(plain.state_dict(), strict=False)
    assert missing == ["evidence.weight"] and not unexpected
    pts = torch.from_numpy(radar_points(SMALL_GRID, 150, 1))
    b0 = torch.zeros(150, dtype=torch.int64)
    with torch.no_grad():
        a, b = plain.encode(pts, b0, 1), ev.encode(pts, b0, 1)
        assert torch.equal(ev.dense_logits(b["planes"], b["evidence"]), plain.dense_logits(a["planes"]))
        # two returns in voxel (5, 8, 4) (x index 5 of 20: x = 5.5 / 20), one in (5, 8, 6), one off the grid
        one = torch.tensor([[2.1, 0.1, -0.3, 10.0, 0.0], [2.3, 0.3, -0.1, 5.0, 1.0], [2.2, 0.2, 0.5, 1.0, 0.0],
                            [9.0, 0.0, 0.0, 1.0, 0.0]])
        assert [tuple(SMALL_GRID.point_to_index(r[:3].numpy()[None])[0]) for r in one[:3]] == [(5, 8, 4)] * 2 + [(5, 8, 6)]
        ev.evidence.weight[0, 0] = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])  # a_d, d = -2..2
        ev.evidence.weight[1, 0] = torch.tensor([0.0, 0.0, 10.0, 0.0, 0.0])  # b_0
        vol = ev.evidence_volume(one, torch.zeros(4, dtype=torch.int64), 1)[0]
        x = 5.5 / 20
        l3, l2 = math.log(3.0), math.log(2.0)  # log(1 + 2), log(1 + 1)
        want = torch.zeros(8)
        for k in range(8):  # voxel k gets a_d from the returns at k + d
            for kk, lg in ((4, l3), (6, l2)):
                d = kk - k
                if -2 <= d <= 2:
                    want[k] += (d + 3 + (10.0 * x if d == 0 else 0.0)) * lg
        assert torch.allclose(vol[5, 8], want, atol=1e-6)
        assert float(vol.abs().sum()) == pytest.approx(float(vol[5, 8].abs().sum()))  # nothing elsewhere
        # the logit of a query is the dense logit of its voxel (queries at the voxel centres)
        out = ev.encode(pts, b0, 1)
        dense = ev.dense_logits(out["planes"], out["evidence"])[0]
        centres = torch.from_numpy(SMALL_GRID.voxel_centers().reshape(1, -1, 3)).float()
        q = ev(pts, b0, 1, centres)["occ_logits"].view(dense.shape)
        assert torch.allclose(q, dense, atol=1e-5) and not torch.allclose(q, plain.dense_logits(a["planes"])[0])
    net = RollsNet(cfg, SMALL_GRID)
    net(pts, b0, 1, centres[:, :64])["occ_logits"].sum().backward()
    assert net.evidence.weight.grad is not None and float(net.evidence.weight.grad.abs().sum()) > 0
    with pytest.raises(RollsError, match="evidence_reach"):
        ModelConfig(evidence_reach=-1)


def test_the_height_map_comes_from_the_occupancy_by_default(tmp_path):
    from rolls_core.inference import occupancy_height

    path = random_checkpoint(tmp_path)
    occ_src, head_src = Predictor.from_checkpoint(path), Predictor.from_checkpoint(path, height_source="head")
    assert occ_src.height_source == "occupancy" and head_src.height_source == "head"
    pts = radar_points(SMALL_GRID, 120, 3)
    a, b = occ_src.predict(pts), head_src.predict(pts)
    np.testing.assert_array_equal(a.occupancy, b.occupancy)
    np.testing.assert_array_equal(a.height_map, occupancy_height(a.occupancy, SMALL_GRID, 0.0))
    assert not np.allclose(a.height_map, b.height_map)  # the head is another estimate
    with pytest.raises(RollsError, match="height source"):
        Predictor.from_checkpoint(path, height_source="lidar")


def test_result_fields(tmp_path):
    pred = Predictor.from_checkpoint(random_checkpoint(tmp_path))
    assert pred.grid == SMALL_GRID and pred.model_id.startswith("stage1-") and pred.has_bev_seg is False
    r = pred.predict(radar_points(SMALL_GRID, 50, 1))
    assert isinstance(r, OccupancyResult)
    assert r.occupancy.shape == (20, 16, 8) and r.occupancy.dtype == np.float32
    assert ((r.occupancy >= 0) & (r.occupancy <= 1)).all()
    assert r.obstacle_grid.shape == (20, 16) and r.obstacle_grid.dtype == np.int8
    assert r.obstacle_grid.min() >= -1 and r.obstacle_grid.max() <= 100
    assert r.height_map.shape == (20, 16) and r.height_map.dtype == np.float32
    assert (r.height_map >= 0.0).all()  # above the ground: ReLU head + height_origin 0 of a ground-aligned grid
    assert r.visible.shape == (20, 16) and r.visible.dtype == bool
    assert ((r.obstacle_grid == -1) == ~r.visible).all()
    assert r.bev_seg is None
    assert set(r.timings) == {"encode", "backbone", "occupancy", "obstacle", "total"}
    # results own their arrays: the next frame does not overwrite them
    before = r.occupancy.copy()
    pred.predict(radar_points(SMALL_GRID, 80, 2))
    np.testing.assert_array_equal(r.occupancy, before)


def test_a_full_detection_lists_grid_is_unknown_where_it_would_be_free_beyond_its_reach(tmp_path):
    from dataclasses import replace

    pred = Predictor.from_checkpoint(random_checkpoint(tmp_path, seed=5))  # a seed whose grid has free cells
    pts = radar_points(SMALL_GRID, 50, 1)
    base = pred.predict(pts).obstacle_grid
    assert pred.obstacle.saturated_reach is False  # off by default: the grid is as without a reach
    off = pred.predict(pts, reach_m=3.0)
    np.testing.assert_array_equal(off.obstacle_grid, base)
    assert off.reach_m is None
    pred.obstacle = replace(pred.obstacle, saturated_reach=True)  # obstacle.saturated_reach: true
    cut = pred.predict(pts, reach_m=3.0)
    c = SMALL_GRID.voxel_centers()[:, :, 0, :2]
    far = np.hypot(c[..., 0] - pred.radar_pose.xyz[0], c[..., 1] - pred.radar_pose.xyz[1]) > 3.0
    free = (base >= 0) & (base < 25)
    assert (far & free).any() and (far & (base >= 25)).any() and (~far & free).any()  # every case is there
    np.testing.assert_array_equal(cut.obstacle_grid, np.where(far & free, -1, base))  # only far free cells
    assert cut.reach_m == 3.0 and pred.predict(pts).reach_m is None


def test_bad_inputs(tmp_path):
    path = random_checkpoint(tmp_path)
    with pytest.raises(RollsError, match="mode"):
        Predictor.from_checkpoint(path, mode="turbo")
    pred = Predictor.from_checkpoint(path)
    with pytest.raises(RollsError, match=r"\[N, 5\].*\(10, 4\)"):
        pred.predict(np.zeros((10, 4), np.float32))
    with pytest.raises(RollsError, match="radar pose"):
        pred.set_radar_pose([0, 0], [0, 0, 0])
    with pytest.raises(RollsError, match="azimuth"):
        Predictor.from_checkpoint(path, fov={"azimuth_half_deg": 0.0})
    # rows with NaN are ignored like points outside the grid
    pts = radar_points(SMALL_GRID, 30, 3)
    with_nan = np.r_[pts, np.full((2, 5), np.nan, np.float32)]
    np.testing.assert_array_equal(pred.predict(pts).occupancy, pred.predict(with_nan).occupancy)


def test_missing_default_model(tmp_path, monkeypatch):
    monkeypatch.setattr(checkpoint, "DEFAULT_CHECKPOINT", tmp_path / "default.pt")
    with pytest.raises(RollsError, match="no bundled default model"):
        Predictor.from_checkpoint(None)


def test_field_of_view_by_hand():
    fov = FovConfig(azimuth_half_deg=56.0, max_range_m=20.0)
    vis = visible_cells(PAPER, fov, (0, 0, 0), (0, 0, 0))
    j = lambda y: int(round((y + 25.6 - 0.2) / 0.4))  # noqa: E731  cell index of a y centre
    i = lambda x: int(round((x - 0.2) / 0.4))  # noqa: E731
    assert vis[i(10.2), j(15.0)]  # atan2(15.0, 10.2) = 55.8 deg
    assert not vis[i(10.2), j(15.4)]  # 56.5 deg
    assert vis[i(19.8), j(0.2)] and not vis[i(20.2), j(0.2)]  # range 19.80 m vs 20.20 m
    # radar yawed 90 deg to the left, 1 m up (height does not matter in BEV)
    vis = visible_cells(PAPER, fov, (0, 0, 1.0), (0, 0, math.pi / 2))
    assert vis[i(0.2), j(10.2)] and not vis[i(10.2), j(0.2)] and not vis[i(0.2), j(-10.2)]


def _scene():
    """Legacy grid, flat ground at z = -1.8 m (voxel layer k = 2 spans [-2.2, -1.8)), and a box
    0.5 m tall standing on it at x in [10, 11.2), y in [0, 1.2): layers k = 3, 4 ([-1.8, -1.0))."""
    X, Y, Z = LEGACY.shape
    occ = np.full((X, Y, Z), 0.02, np.float32)
    occ[:, :, 2] = 0.9  # ground
    occ[:, :, :2] = 0.6  # below the ground surface: unobserved, whatever the net says
    occ[25:28, 64:67, 3:5] = 0.95  # the box
    return occ


def test_flat_ground_is_not_an_obstacle_but_a_half_metre_box_is():
    occ = _scene()
    vis = np.ones(LEGACY.bev_shape, bool)
    vis[:, :10] = False
    grid_, ground = obstacle_band(LEGACY, ObstacleConfig(), occ, vis, -1.7)  # band 0.25 .. 2.0 m above ground
    assert ground == pytest.approx(-1.8)  # top face of the lowest occupied run (layers 0..2), 0.1 m off the mount
    assert (grid_[25:28, 64:67] == 95).all()
    box = np.zeros(LEGACY.bev_shape, bool)
    box[25:28, 64:67] = True
    assert (grid_[~box & vis] == 2).all()  # ground cells: only the free-space 0.02 shows
    assert (grid_[~vis] == -1).all()
    # a box lower than the band's bottom is not an obstacle: raise the band above 0.4 m
    high, _ = obstacle_band(LEGACY, ObstacleConfig(band=(0.45, 2.0)), occ, vis, -1.8)
    assert (high[25:28, 64:67] == 95).all()  # layer 4 ([-1.4, -1.0)) still overlaps [-1.35, 0.2)
    low_box = occ.copy()
    low_box[25:28, 64:67, 4] = 0.02  # now the box is 0.4 m tall: layer 3 only
    high, _ = obstacle_band(LEGACY, ObstacleConfig(band=(0.45, 2.0)), low_box, vis, -1.8)
    assert (high[25:28, 64:67] == 2).all()


def test_obstacle_band_in_grid_z_and_ground_fallback():
    occ = _scene()
    vis = np.ones(LEGACY.bev_shape, bool)
    # absolute band [-1.5, 0.0) in grid z: layers 3..7 ([-1.8, 0.2)) overlap it
    g, ground = obstacle_band(LEGACY, ObstacleConfig(reference="grid", band=(-1.5, 0.0)), occ, vis, -1.8)
    assert ground is None and (g[25:28, 64:67] == 95).all() and g[0, 0] == 2
    # a band that includes the ground layer marks the ground (90) everywhere
    g, _ = obstacle_band(LEGACY, ObstacleConfig(reference="grid", band=(-2.0, 0.0)), occ, vis, -1.8)
    assert g[0, 0] == 90
    # nothing occupied: too few columns for an estimate, the mounting ground is used
    empty = np.zeros_like(occ)
    g, ground = obstacle_band(LEGACY, ObstacleConfig(), empty, vis, -1.7)
    assert ground == -1.7 and (g == 0).all()


def test_predictor_uses_the_pose_for_visible(tmp_path):
    pred = Predictor.from_checkpoint(random_checkpoint(tmp_path), fov={"azimuth_half_deg": 30.0, "max_range_m": 100.0})
    assert pred.radar_pose.xyz.tolist() == list(DEFAULT_RADAR_MOUNT[0])  # the simulator's mount to start with
    pred.set_radar_pose((0.0, 0.0, 0.5), (0.0, 0.0, 0.0))  # at the grid's back edge, 0.5 m up
    ahead = pred.predict(np.zeros((0, 5), np.float32)).visible
    pred.set_radar_pose((4.0, 0.0, 0.5), (0.0, 0.0, math.pi))  # in the middle, looking back
    back = pred.predict(np.zeros((0, 5), np.float32)).visible
    np.testing.assert_array_equal(ahead, visible_cells(SMALL_GRID, pred.fov, (0, 0, 0), (0, 0, 0)))
    assert ahead[15, 8] and not back[15, 8]  # x = 6.2 m, y = 0.2 m: in front of the origin, behind x = 4
    assert back[2, 8] and ahead[2, 8]  # x = 1.0 m: both see it


def test_bf16_backbone_is_close_to_fp32_and_leaves_the_model_alone(tmp_path, monkeypatch):
    path = random_checkpoint(tmp_path)
    pts = radar_points(SMALL_GRID, 200, seed=3)
    ref = Predictor.from_checkpoint(path).predict(pts)
    bf = Predictor.from_checkpoint(path, precision="bf16")
    assert bf.precision == "bf16"
    got = bf.predict(pts)
    # bfloat16 keeps 8 significant bits: the probabilities move a little, not a lot
    diff = np.abs(got.occupancy - ref.occupancy)
    assert 0.0 < diff.max() <= 0.05 and diff.mean() <= 0.01
    assert np.mean(got.obstacle_grid == ref.obstacle_grid) >= 0.9
    # the float32 weights are untouched: a float32 predictor of the same model still agrees exactly
    again = Predictor(bf.ckpt).predict(pts)
    assert np.abs(again.occupancy - ref.occupancy).max() <= 1e-6
    # auto: bf16 only where the CPU has native bfloat16 units
    import rolls_core.inference as inference
    for native, want in ((True, "bf16"), (False, "fp32")):
        monkeypatch.setattr(inference, "native_bf16", lambda native=native: native)
        assert Predictor.from_checkpoint(path, precision="auto").precision == want
    with pytest.raises(RollsError, match="precision must be one of fp32, bf16, auto"):
        Predictor.from_checkpoint(path, precision="fp16")
    with pytest.raises(RollsError, match="bf16 needs the torch backend"):
        Predictor.from_checkpoint(path, precision="bf16", backend="onnxruntime")
