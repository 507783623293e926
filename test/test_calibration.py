"""Calibration: the fit recovers a known miscalibration, the checkpoint record, and the Predictor applying it."""
import math

import numpy as np
import pytest
import torch

from rolls_core import checkpoint
from rolls_core.calibration import bce, calibrated, fit_temperature_bias
from rolls_core.cli import main as rolls_main
from rolls_core.data import LabelsConfig, build_cache
from rolls_core.data.cache import BagFrames
from rolls_core.errors import RollsError
from rolls_core.eval.navigation import expected_calibration_error
from rolls_core.grid import GridSpec
from rolls_core.inference import Predictor
from rolls_core.labels.frame import frame_rng, label_frame
from test_inference import SMALL, random_checkpoint

GRID = GridSpec(x_range=(0.0, 12.8), y_range=(-6.4, 6.4), z_range=(-0.4, 3.6), voxel_size=0.4)  # 32 x 32 x 10


def make_checkpoint(tmp_path, name="m.pt", seed=0):
    """A random model on GRID with spread-out logits (test_inference's helper)."""
    return random_checkpoint(tmp_path, grid=GRID, cfg=SMALL, name=name, seed=seed)


def radar_points(n, seed):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([1.0, -5.0, 0.0], [11.0, 5.0, 3.0], (n, 3))
    return np.c_[xyz, rng.normal(10, 5, n), rng.normal(0, 2, n)].astype(np.float32)


def test_fit_recovers_a_known_miscalibration():
    # truth: P(occupied) = sigmoid(t); the model says l = 3 t + 1, so sigmoid(l / T + b) = sigmoid(t)
    # needs (3 t + 1) / T + b = t for every t: T = 3, b = -1/3
    rng = np.random.default_rng(0)
    t = rng.normal(0.0, 2.0, 200_000)
    occ = rng.random(t.size) < 1 / (1 + np.exp(-t))
    logits = 3 * t + 1
    temp, bias = fit_temperature_bias(logits, occ)
    assert temp == pytest.approx(3.0, abs=0.06) and bias == pytest.approx(-1 / 3, abs=0.03)
    before, after = calibrated(logits, 1.0, 0.0), calibrated(logits, temp, bias)
    assert expected_calibration_error(before, occ) > 0.05 and expected_calibration_error(after, occ) < 0.01
    assert bce(after, occ) < bce(before, occ)


def test_fit_needs_both_classes():
    with pytest.raises(RollsError, match="both occupied and free"):
        fit_temperature_bias(np.zeros(10), np.zeros(10, bool))


def test_checkpoint_round_trip_with_calibration(tmp_path):
    src = make_checkpoint(tmp_path)
    assert checkpoint.load(src).temperature_bias == (1.0, 0.0)  # no record: identity
    record = {"temperature": 2.5, "bias": -0.75, "fitted_on": {"frames": 3, "voxels": 1200, "ece_before": 0.2,
                                                               "ece_after": 0.01}}
    out = checkpoint.with_calibration(src, record, tmp_path / "cal.pt")
    raw = torch.load(out, weights_only=True)
    assert raw["calibration"] == record
    ck = checkpoint.load(out)
    assert ck.temperature_bias == (2.5, -0.75) and ck.calibration["fitted_on"]["voxels"] == 1200
    assert ck.summary()["calibration"]["temperature"] == 2.5
    torch.testing.assert_close(ck.state_dict, checkpoint.load(src).state_dict, rtol=0, atol=0)
    assert "- published p = sigmoid(logit / 2.5 + -0.75)" in checkpoint.model_card_markdown(ck)
    for bad in ({"temperature": 0.0, "bias": 0.0}, {"temperature": 1.0, "bias": math.inf}, {"bias": 0.0}):
        with pytest.raises(RollsError, match="calibration"):
            checkpoint.with_calibration(src, bad, tmp_path / "bad.pt")
    assert not (tmp_path / "bad.pt").exists()


@pytest.mark.parametrize("mode", ["fast", "naive"])
def test_predictor_publishes_sigmoid_of_logit_over_t_plus_b(tmp_path, mode):
    src = make_checkpoint(tmp_path)
    cal = checkpoint.with_calibration(src, {"temperature": 2.0, "bias": -1.5}, tmp_path / "cal.pt")
    # the height head's map, which calibration must not touch (the default map follows the occupancy)
    plain = Predictor.from_checkpoint(src, mode=mode, height_source="head")
    calib = Predictor.from_checkpoint(cal, mode=mode, height_source="head")
    pts = radar_points(300, seed=1)
    logits = plain.logits(pts)
    assert logits.std() > 0.05  # the logits vary over the grid: the comparison is not vacuous
    a, b = plain.predict(pts), calib.predict(pts)
    # uncalibrated: exactly the sigmoid of the logits (bit for bit); calibrated: of logit / 2 - 1.5
    np.testing.assert_array_equal(a.occupancy, torch.from_numpy(logits).sigmoid().numpy())
    np.testing.assert_array_equal(b.occupancy, torch.from_numpy(logits).div(2.0).add(-1.5).sigmoid().numpy())
    np.testing.assert_array_equal(calib.logits(pts), logits)  # the logits themselves stay uncalibrated
    np.testing.assert_array_equal(a.height_map, b.height_map)
    assert (b.occupancy < a.occupancy).mean() > 0.9  # b = -1.5 lowers almost every p


def synthetic_frames(stem, n, cfg):
    """A wall at x = 5 m seen by the LiDAR at (0, 0, 1), radar points on it."""
    rng = np.random.default_rng(1)
    for i in range(n):
        y, z = rng.uniform(-5, 5, 3000), rng.uniform(0.0, 3.0, 3000)
        lidar = np.stack([np.full_like(y, 5.0), y, z, rng.uniform(0, 100, y.size), 0 * y], 1)
        radar = np.stack([np.full(40, 5.0), rng.uniform(-5, 5, 40), rng.uniform(0, 3, 40),
                          rng.uniform(0, 30, 40), rng.uniform(-2, 2, 40)], 1)
        yield label_frame(radar, lidar, np.array([0.0, 0.0, 1.0]), cfg, frame_rng(0, stem, i), f"{stem}:{i}", (i, i))


def test_rolls_calibrate_on_a_cache(tmp_path, capsys):
    from rolls_core.config import from_dict

    cfg = from_dict(LabelsConfig, {"grid": GRID.to_dict(), "queries": {"num_queries": 256}})
    (tmp_path / "a.mcap").write_bytes(b"x")
    t = np.eye(4)
    t[:3, 3] = [0.2, 0.0, 0.8]
    report = {"radar_scans": 4, "extrinsic": {"T_grid_radar": t.tolist()}}
    build_cache([tmp_path / "a.mcap"], tmp_path / "val", cfg, progress=False, log=lambda m: None,
                reader=lambda bag, stem, c: BagFrames(synthetic_frames(stem, 4, c), dict(report)))
    src = make_checkpoint(tmp_path)
    rc = rolls_main(["calibrate", "--checkpoint", str(src), "--cache", str(tmp_path / "val"),
                     "--out", str(tmp_path / "cal.pt"), "--max-frames", "3", "--no-progress"])
    assert rc == 0 and "rolls calibrate: T = " in capsys.readouterr().out
    ck = checkpoint.load(tmp_path / "cal.pt")
    f = ck.calibration["fitted_on"]
    assert f["frames"] == 3 and f["voxels"] > 100 and 0 < f["occupied_share"] < 1
    assert f["bce_after"] <= f["bce_before"] + 1e-9  # the fit starts from the identity
    assert checkpoint.load(src).calibration == {}  # the source is left as it was
    rc = rolls_main(["info", str(tmp_path / "cal.pt")])
    assert rc == 0 and "## Calibration" in capsys.readouterr().out
    # a cache on another grid is refused by name
    other = from_dict(LabelsConfig, {"grid": {**GRID.to_dict(), "x_range": [0.0, 6.4]}, "queries": {"num_queries": 64}})
    build_cache([tmp_path / "a.mcap"], tmp_path / "other", other, progress=False, log=lambda m: None,
                reader=lambda bag, stem, c: BagFrames(synthetic_frames(stem, 1, c), dict(report)))
    assert rolls_main(["calibrate", "--checkpoint", str(src), "--cache", str(tmp_path / "other")]) == 1
    assert "differs from the checkpoint" in capsys.readouterr().err
