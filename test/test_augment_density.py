"""Radar density / power / elevation randomisation of the training augmentation."""
import math

import numpy as np
import pytest

from rolls_core.data import AugmentConfig
from rolls_core.data.dataset import augment_sample, mirror_y, perturb_elevation, radar_origins, rotate_yaw
from rolls_core.errors import RollsError
from rolls_core.grid import GridSpec
from rolls_core.labels import radar_mask

GRID = GridSpec(x_range=(0.0, 12.8), y_range=(-6.4, 6.4), z_range=(-2.0, 2.0), voxel_size=0.4)
OFF = dict(mirror_y_prob=0.0, yaw_max_deg=0.0, radar_dropout=0.0)


def make_sample(n_radar=400, seed=0):
    """A frame by hand: radar points on a wall at x = 8 m, LiDAR at the origin."""
    rng = np.random.default_rng(seed)
    radar = np.stack([np.full(n_radar, 8.0), rng.uniform(-5, 5, n_radar), rng.uniform(-1, 1, n_radar),
                      rng.uniform(0, 30, n_radar), rng.uniform(-2, 2, n_radar)], 1).astype(np.float32)
    lidar = np.stack([np.full(500, 8.0), rng.uniform(-5, 5, 500), rng.uniform(-1.5, 1.5, 500),
                      np.zeros(500), np.zeros(500)], 1).astype(np.float32)
    queries = rng.uniform([0.5, -6, -1.9], [12.5, 6, 1.9], (64, 3)).astype(np.float32)
    hm = np.zeros(GRID.bev_shape, np.float32)
    return {"radar": radar, "lidar": lidar, "queries": queries, "query_labels": rng.integers(0, 2, 64).astype(np.uint8),
            "height_map": hm, "height_valid": hm > 0, "radar_mask": radar_mask(radar, GRID),
            "lidar_origin": np.zeros(3, np.float32), "radar_origin": np.array([0.5, 0.0, -0.5]), "frame_id": "a:0"}


def test_keep_min_mean_fraction_is_the_log_uniform_expectation():
    # k ~ log-uniform on [m, 1]: E[k] = (1 - m) / ln(1 / m) = 0.95 / 2.9957 = 0.3171 for m = 0.05
    cfg, sample, rng = AugmentConfig(keep_min=0.05, **OFF), make_sample(), np.random.default_rng(1)
    kept = np.array([augment_sample(sample, cfg, GRID, rng)["radar"].shape[0] for _ in range(2000)]) / 400
    assert kept.mean() == pytest.approx(0.3171, abs=0.015)
    assert kept.min() < 0.1 and kept.max() > 0.9  # the whole range is drawn
    # a quarter of the draws keep less than 0.05 ** 0.75 = 0.106 (log-uniform quartile)
    assert np.mean(kept < 0.106) == pytest.approx(0.25, abs=0.04)


def test_power_offset_is_one_bounded_shift_per_frame():
    cfg, sample, rng = AugmentConfig(power_offset_db=6.0, **OFF), make_sample(), np.random.default_rng(2)
    shifts = []
    for _ in range(300):
        out = augment_sample(sample, cfg, GRID, rng)
        d = out["radar"][:, 3] - sample["radar"][:, 3]
        assert np.ptp(d) < 1e-4  # the same offset for every point of the frame
        np.testing.assert_array_equal(out["radar"][:, [0, 1, 2, 4]], sample["radar"][:, [0, 1, 2, 4]])
        shifts.append(d[0])
    shifts = np.array(shifts)
    assert shifts.min() >= -6.0 - 1e-4 and shifts.max() <= 6.0 + 1e-4
    assert shifts.min() < -5.0 and shifts.max() > 5.0  # U(-6, 6): both ends reached in 300 draws


def test_elevation_noise_keeps_range_and_azimuth_from_the_radar_and_moves_z():
    cfg, sample = AugmentConfig(elevation_noise_deg=3.0, **OFF), make_sample()
    out = augment_sample(sample, cfg, GRID, np.random.default_rng(3))
    o = sample["radar_origin"]
    assert out["radar"].shape[0] > 350  # a few near the grid's top/bottom may leave it
    # x and y change too (cos(elevation) shrinks the horizontal range): match points on their unique power
    order = np.argsort(sample["radar"][:, 3])
    idx = order[np.searchsorted(sample["radar"][order, 3], out["radar"][:, 3])]
    before, after = sample["radar"][idx].astype(np.float64), out["radar"].astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(after[:, :3] - o, axis=1), np.linalg.norm(before[:, :3] - o, axis=1),
                               atol=1e-4)
    np.testing.assert_allclose(np.arctan2(after[:, 1] - o[1], after[:, 0] - o[0]),
                               np.arctan2(before[:, 1] - o[1], before[:, 0] - o[0]), atol=1e-5)
    dz = after[:, 2] - before[:, 2]
    assert np.abs(dz).max() > 0.05 and np.abs(dz).max() < 9.0 * math.radians(4 * 3.0)  # under 4 sigma at 9 m
    assert out["radar_mask"].sum() == radar_mask(out["radar"], GRID).sum()


def test_perturb_elevation_by_hand():
    # a point 10 m ahead of a sensor at 1 m height, tilted up by 30 degrees: (1 + 8.660, 0, 1 + 5)
    p = np.array([[11.0, 0.0, 1.0, 7.0]])
    out = perturb_elevation(p, np.array([1.0, 0.0, 1.0]), np.array([math.radians(30)]))
    np.testing.assert_allclose(out, [[1 + 10 * math.cos(math.radians(30)), 0.0, 6.0, 7.0]], atol=1e-9)


def test_points_pushed_out_of_the_grid_are_dropped():
    sample = make_sample()
    out = augment_sample(sample, AugmentConfig(elevation_noise_deg=30.0, **OFF), GRID, np.random.default_rng(4))
    assert 0 < out["radar"].shape[0] < 400 and GRID.in_bounds(out["radar"]).all()


def test_radar_origin_from_the_manifest_else_nan():
    t = np.eye(4)
    t[:3, 3] = [0.3, -0.1, 0.9]
    manifest = {"bags": [{"stem": "a", "extrinsic": {"T_grid_radar": t.tolist()}}, {"stem": "b"}],
                "shards": [{"bag": "a", "frames": 2}, {"bag": "b", "frames": 1}, {"bag": "a", "frames": 1}]}
    o = radar_origins(manifest)
    np.testing.assert_array_equal(o[[0, 1, 3]], [[0.3, -0.1, 0.9]] * 3)
    assert np.isnan(o[2]).all()


def test_nan_radar_origin_falls_back_to_the_lidar_origin():
    sample = dict(make_sample(), radar_origin=np.full(3, np.nan))
    cfg = AugmentConfig(elevation_noise_deg=3.0, **OFF)
    a = augment_sample(sample, cfg, GRID, np.random.default_rng(5))
    b = augment_sample(dict(sample, radar_origin=np.zeros(3)), cfg, GRID, np.random.default_rng(5))
    np.testing.assert_array_equal(a["radar"], b["radar"])


def test_defaults_draw_nothing_new():
    """The default config gives, for the same seed, exactly the mirror / yaw / dropout output."""
    sample, cfg = make_sample(), AugmentConfig()
    assert (cfg.keep_min, cfg.power_offset_db, cfg.elevation_noise_deg) == (1.0, 0.0, 0.0)
    for seed in range(4):
        got = augment_sample(dict(sample), cfg, GRID, np.random.default_rng(seed))
        rng = np.random.default_rng(seed)
        ref = mirror_y(sample) if rng.random() < cfg.mirror_y_prob else sample
        ref = rotate_yaw(ref, math.radians(rng.uniform(-cfg.yaw_max_deg, cfg.yaw_max_deg)), GRID, rng)
        ref = ref["radar"][rng.random(ref["radar"].shape[0]) >= cfg.radar_dropout]
        assert got["radar"].tobytes() == ref.tobytes()


@pytest.mark.parametrize("bad", [{"keep_min": 0.0}, {"keep_min": 1.5}, {"power_offset_db": -1.0},
                                 {"elevation_noise_deg": 31.0}])
def test_bad_ranges_are_refused(bad):
    with pytest.raises(RollsError, match=f"augment.{next(iter(bad))}"):
        AugmentConfig(**bad).validate()
