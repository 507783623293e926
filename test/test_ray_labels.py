"""Voxel ray labels: a ray by hand, occupied over free, mirror / yaw, per-step calibrated sampling,
and a short training run with the ray term."""
import json
import math

import numpy as np
import pytest
import torch

from rolls_core.data.dataset import RollsDataset, collate, mirror_y, rotate_yaw
from rolls_core.grid import GridSpec
from rolls_core.labels.rays import RAY_FREE, RAY_OCC, RAY_UNKNOWN, ray_voxel_labels
from rolls_core.model.ray_loss import (ColumnLossConfig, RayLossConfig, band_layers, column_bce, column_samples,
                                      column_truth, ray_strata, ray_voxel_samples, weighted_bce)
from rolls_core.train import train
from test_train import config, make_cache

# 10 x 2 x 2 voxels of 0.4 m; the sensor sits at the centre of voxel (0, 1, 1)
LINE = GridSpec(x_range=(0.0, 4.0), y_range=(-0.4, 0.4), z_range=(-0.4, 0.4), voxel_size=0.4)
ORIGIN = np.array([0.2, 0.2, 0.2])


def test_one_ray_by_hand():
    # one return at x = 2.2 m (voxel 5) straight along x; free ends 0.4 m before it (x < 1.8: voxel 4)
    lab = ray_voxel_labels(np.array([[2.2, 0.2, 0.2]]), ORIGIN, LINE, np.random.default_rng(0))
    assert lab.shape == (10, 2, 2) and lab.dtype == np.uint8
    assert (lab[0:5, 1, 1] == RAY_FREE).all()  # the sensor's voxel to the one before the return
    assert lab[5, 1, 1] == RAY_OCC
    assert (lab[6:, 1, 1] == RAY_UNKNOWN).all()  # behind the return
    lab[:, 1, 1] = RAY_UNKNOWN
    assert (lab == RAY_UNKNOWN).all()  # no other row was touched


def test_occupied_wins_over_free_and_ego_returns_are_dropped():
    # the far return's ray crosses voxel 2, which holds the near return; a return 0.3 m away is ego
    pts = np.array([[3.4, 0.2, 0.2], [1.0, 0.2, 0.2], [0.5, 0.2, 0.2]])
    lab = ray_voxel_labels(pts, ORIGIN, LINE, np.random.default_rng(0))
    assert lab[:, 1, 1].tolist() == [0, 0, 1, 0, 0, 0, 0, 0, 1, 255]


def sample(labels: np.ndarray) -> dict:
    """A minimal cache frame around ``ray_labels`` (one radar / LiDAR point, one query)."""
    p = np.array([[0.5, 0.5, 0.1, 10.0, 0.0]], np.float32)
    return {"radar": p.copy(), "lidar": p.copy(), "queries": p[:, :3].copy(),
            "query_labels": np.ones(1, np.uint8), "lidar_origin": np.zeros(3, np.float32), "ray_labels": labels}


SQUARE = GridSpec(x_range=(-1.6, 1.6), y_range=(-1.6, 1.6), z_range=(0.0, 0.4), voxel_size=0.4)  # 8 x 8 x 1


def test_mirror_and_yaw_move_a_known_voxel():
    lab = np.zeros((8, 8, 1), np.uint8)
    lab[6, 4, 0] = RAY_OCC  # centre (1.0, 0.2)
    m = mirror_y(sample(lab))["ray_labels"]
    assert m[6, 3, 0] == RAY_OCC and (m == RAY_OCC).sum() == 1  # y 0.2 -> -0.2: row 3
    r = rotate_yaw(sample(lab), math.pi / 2, SQUARE, np.random.default_rng(0))["ray_labels"]
    assert r[3, 6, 0] == RAY_OCC and (r == RAY_OCC).sum() == 1  # (1.0, 0.2) -> (-0.2, 1.0)
    assert (r != RAY_UNKNOWN).all()  # a quarter turn of a centred square brings nothing in from outside
    r = rotate_yaw(sample(lab), math.pi / 4, SQUARE, np.random.default_rng(0))["ray_labels"]
    assert r[7, 7, 0] == RAY_UNKNOWN and r[0, 0, 0] == RAY_UNKNOWN  # corners come from outside the grid
    assert r[4, 4, 0] == RAY_FREE


def tiny_labels() -> torch.Tensor:
    """Three frames of 6 x 1 x 1 voxels (0.4 m): by hand, frame 0 has occupied {0}, near free {1},
    far free {2, 3, 4}, unknown {5}; frame 1 only far free {0..4}; frame 2 nothing observed."""
    lab = torch.full((3, 6, 1, 1), RAY_UNKNOWN, dtype=torch.uint8)
    lab[0, :5, 0, 0] = torch.tensor([1, 0, 0, 0, 0], dtype=torch.uint8)
    lab[1, :5, 0, 0] = 0
    return lab


def test_strata_by_hand():
    assert ray_strata(tiny_labels())[:, :, 0, 0].tolist() == [[0, 1, 2, 2, 2, 3], [2, 2, 2, 2, 2, 3], [3] * 6]


def test_per_step_samples_are_fresh_observed_surface_biased_and_calibrated():
    lab = tiny_labels()
    cfg = RayLossConfig(samples=10, occupied_share=0.5, near_free_share=0.3)  # counts 5, 3, 2
    torch.manual_seed(0)
    p1, l1, w1 = ray_voxel_samples(lab, [0.0, 0.0, 0.0], [0.4, 0.4, 0.4], cfg)
    p2, _, _ = ray_voxel_samples(lab, [0.0, 0.0, 0.0], [0.4, 0.4, 0.4], cfg)
    assert p1.shape == (3, 10, 3) and not torch.equal(p1, p2)  # drawn afresh each step
    vox = torch.floor(p1[..., 0] / 0.4).long()
    assert (p1[..., 1:] >= 0).all() and (p1[..., 1:] < 0.4).all()
    # frame 0: 5 samples in the occupied voxel, 3 next to it, 2 further out; never the unknown voxel
    assert vox[0, :5].tolist() == [0] * 5 and vox[0, 5:8].tolist() == [1] * 3 and set(vox[0, 8:].tolist()) <= {2, 3, 4}
    assert l1[0].tolist() == [1.0] * 5 + [0.0] * 5
    # weights pi / q: occupied (1/5) / (5/10) = 0.4, near (1/5) / (3/10) = 2/3, far (3/5) / (2/10) = 3
    assert torch.allclose(w1[0], torch.tensor([0.4] * 5 + [2 / 3] * 3 + [3.0] * 2))
    # the weighted occupied share is the natural one (1 of 5 observed voxels), not the sampled 5 of 10
    assert math.isclose(float((w1[0] * l1[0]).mean()), 0.2, rel_tol=1e-6)
    assert math.isclose(float(w1[0].mean()), 1.0, rel_tol=1e-6)
    # frame 1 lacks occupied and near-free voxels: all its samples are far free, weight 1
    assert set(vox[1].tolist()) <= {0, 1, 2, 3, 4} and (l1[1] == 0).all() and torch.allclose(w1[1], torch.ones(10))
    assert (w1[2] == 0).all()  # nothing observed: no weight
    # so a constant logit minimising the weighted BCE of frame 0 predicts p = 0.2
    z = torch.zeros((), requires_grad=True)
    opt = torch.optim.SGD([z], lr=2.0)
    for _ in range(300):
        opt.zero_grad()
        weighted_bce(z.expand(1, 10), l1[:1], w1[:1]).backward()
        opt.step()
    assert math.isclose(float(torch.sigmoid(z.detach())), 0.2, abs_tol=1e-3)


def test_band_weight_counts_the_band_voxels_that_many_times_and_keeps_a_mean_weight_of_one():
    # one column of 4 voxels, z from -0.2 m: the ground's voxel holds a return, the three above are free
    lab = torch.tensor([1, 0, 0, 0], dtype=torch.uint8).reshape(1, 1, 1, 4)
    lower, voxel = [0.0, 0.0, -0.2], [0.4, 0.4, 0.4]
    cfg = RayLossConfig(samples=8, occupied_share=0.25, near_free_share=0.25)  # counts 2, 2, 4
    _, l0, w0 = ray_voxel_samples(lab, lower, voxel, cfg)
    assert torch.allclose(w0, torch.ones(1, 8))  # pi / q = 1 in every stratum
    cfg.band_weight = 3.0  # centres 0.4, 0.8, 1.2 m lie in the band [0.25, 2.0); the ground's (0) does not
    p, l, w = ray_voxel_samples(lab, lower, voxel, cfg)
    assert torch.equal(l, l0)
    # mean multiplier over the 4 observed voxels (1 + 3 + 3 + 3) / 4 = 2.5: the ground 1 / 2.5, the band 3 / 2.5
    assert torch.allclose(w, torch.tensor([[0.4] * 2 + [1.2] * 6]))
    assert math.isclose(float(w.mean()), 1.0, rel_tol=1e-6)
    assert (p[0, :2, 2] < 0.2).all() and (p[0, 2:, 2] >= 0.2).all()  # the ground voxel first, then the band
    with pytest.raises(Exception, match="band_weight"):
        RayLossConfig(band_weight=0.0).validate()
    with pytest.raises(Exception, match="low < high"):
        RayLossConfig(band=(2.0, 0.25)).validate()


def test_column_truth_and_samples_by_hand():
    """Four columns of 7 voxels, z from -0.2 m (band [0.25, 2.0): the layers 0.2-2.2 m, not the
    ground's nor the top one): a car (a return at 0.6-1.0 m), the road (its ground voxel hit, the
    air above crossed), the road under an overhang (a return at 2.2-2.6 m, above the band) and an
    unseen column. Two obstacle and two free draws of 4: weights pi / q = (1/3) / (1/2) and (2/3) / (1/2)."""
    U, F_, O = RAY_UNKNOWN, RAY_FREE, RAY_OCC
    lab = torch.tensor([[O, F_, O, U, U, U, U], [O] + [F_] * 6, [O] + [F_] * 5 + [O], [U] * 7],
                       dtype=torch.uint8).reshape(1, 4, 1, 7)
    lower, voxel = [0.0, 0.0, -0.2], [0.4, 0.4, 0.4]
    layers = band_layers(-0.2, 0.4, 7, (0.25, 2.0))
    assert layers.tolist() == [False, True, True, True, True, True, False]
    obstacle, free = column_truth(lab, layers)
    assert obstacle[0, :, 0].tolist() == [True, False, False, False]
    assert free[0, :, 0].tolist() == [False, True, True, False]
    cfg = ColumnLossConfig(samples=4, obstacle_share=0.5)
    points, labels, weights = column_samples(lab, lower, voxel, cfg)
    assert points.shape == (1, 20, 3) and labels.tolist() == [[1.0, 1.0, 0.0, 0.0]]
    assert torch.allclose(weights, torch.tensor([[2 / 3, 2 / 3, 4 / 3, 4 / 3]]))
    col = points.reshape(1, 4, 5, 3)
    assert torch.allclose(col[0, :2, :, 0], torch.tensor(0.2))  # the car's column centre, x = 0.2 m
    assert torch.allclose(col[0, 0, :, 2], torch.tensor([0.4, 0.8, 1.2, 1.6, 2.0]))
    assert all(math.isclose(x, 0.6, abs_tol=1e-6) or math.isclose(x, 1.0, abs_tol=1e-6)
               for x in col[0, 2:, 0, 0].tolist())  # the two free columns
    cfg.obstacle_weight = 2.0
    assert torch.allclose(column_samples(lab, lower, voxel, cfg)[2], torch.tensor([[4 / 3, 4 / 3, 4 / 3, 4 / 3]]))
    # the term reads each column's largest band logit: the obstacle column's 3.0, the free one's 0.0
    logits = torch.tensor([[-5.0, 3.0, -5.0, -5.0, -1.0, 0.0, -2.0, -3.0]])
    bce = column_bce(logits, torch.tensor([[1.0, 0.0]]), torch.ones(1, 2))
    assert math.isclose(float(bce), (math.log1p(math.exp(-3.0)) + math.log(2.0)) / 2, rel_tol=1e-6)
    with pytest.raises(Exception, match="obstacle_weight"):
        ColumnLossConfig(obstacle_weight=0.0).validate()


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return make_cache(tmp_path_factory.mktemp("rays"), {"seq.mcap": 10})


def test_cache_frames_carry_ray_labels_into_the_batch(cache):
    ds = RollsDataset(cache)
    batch = collate([ds[0], ds[1]])
    lab = batch["ray_labels"]
    assert lab.shape == (2, 16, 16, 8) and lab.dtype == torch.uint8
    assert set(torch.unique(lab).tolist()) == {RAY_FREE, RAY_OCC, RAY_UNKNOWN}
    # frame 0's wall stands at x = 3.0 m (voxel 7): the row in front of it is free, the wall occupied
    assert lab[0, 7, 8, 4] == RAY_OCC and lab[0, 3, 8, 4] == RAY_FREE


def test_resampled_queries_differ_per_visit_with_the_cached_counts(cache):
    fixed = RollsDataset(cache)
    fresh = RollsDataset(cache, resample_queries=True)
    a, b = fresh[0], fresh[0]
    assert a["queries"].shape == fixed[0]["queries"].shape == (128, 3)
    assert not torch.equal(a["queries"], b["queries"]) and torch.equal(fixed[0]["queries"], fixed[0]["queries"])
    assert float(a["query_labels"].sum()) == float(fixed[0]["query_labels"].sum()) == 64  # occupied_fraction 0.5


def test_three_steps_with_the_ray_term(cache, tmp_path):
    res = train(config(cache, "max_steps=3", "loss.supervision=rays", "loss.rays.samples=256",
                       "data.resample_queries=true"), tmp_path / "run")
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in rows if r["kind"] == "train"]
    assert [r["step"] for r in steps] == [1, 2, 3]
    for r in steps:
        assert math.isfinite(r["rays"]) and r["rays"] > 0
        assert math.isclose(r["loss"], r["height1"] + r["height2"] + r["occ"] + r["rays"], rel_tol=1e-5)
    assert 0.0 <= res.val["ray_iou"] <= 1.0 and math.isfinite(res.val["ray_bce"]) and "rays" in res.val


def test_three_steps_with_the_column_term(cache, tmp_path):
    res = train(config(cache, "max_steps=3", "loss.supervision=rays", "loss.rays.samples=256", "loss.w_columns=0.5",
                       "loss.columns.samples=64", "data.resample_queries=true"), tmp_path / "run")
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    for r in (r for r in rows if r["kind"] == "train"):
        assert math.isfinite(r["columns"]) and r["columns"] > 0
        assert math.isclose(r["loss"], r["height1"] + r["height2"] + r["occ"] + r["rays"] + 0.5 * r["columns"],
                            rel_tol=1e-5)
    assert math.isfinite(res.val["column_bce"]) and 0.0 <= res.val["column_f1"] <= 1.0 and "columns" in res.val
    with pytest.raises(Exception, match="w_columns"):
        train(config(cache, "max_steps=1", "loss.w_columns=1.0"), tmp_path / "bad")
