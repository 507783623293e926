"""``rolls eval --scans``: the learned model reads the last K radar scans, and metrics.json records
K, the moving-detection precision / recall and the Doppler ego-velocity error against /odom."""
import json

import numpy as np
import pytest
import torch

from rolls_core import checkpoint
from rolls_core.cli import main
from rolls_core.eval.dynamic import DynamicScore
from rolls_core.grid import GridSpec
from rolls_core.model import ModelConfig, RollsNet
from simdata import make_sim_bag

GRID = GridSpec.from_dict({"x_range": [0, 12.8], "y_range": [-6.4, 6.4], "z_range": [-3, 3], "voxel_size": 0.4})


def test_dynamic_score_counts_by_hand():
    s = DynamicScore()
    pred = np.array([True, True, False, True, True])
    speed = np.array([2.0, 0.0, 3.0, 0.8, 2.0])  # a mover, static, a missed mover, a slow mover, a far mover
    near = np.array([True, True, True, True, False])
    s.add(pred, speed, near)
    assert (s.tp, s.fp, s.fn) == (1, 1, 1)  # the slow and the far points count neither way
    assert s.summary()["dynamic_precision"] == 0.5 and s.summary()["dynamic_recall"] == 0.5


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    bag = make_sim_bag(root, frames=4)
    torch.manual_seed(0)
    small = ModelConfig(point_channels=(8,), pool_groups=(2, 2, 2), plane_channels=8, backbone_channels=(8, 16),
                        tpv_channels=8, occ_hidden=(16,))
    ckpt = checkpoint.save(root / "s1.pt", RollsNet(small, GRID).eval(), stage="stage1")
    return root, bag, ckpt


def _eval(setup, scans, tmp, *extra):
    root, bag, ckpt = setup
    out = tmp / f"k{scans}{'_'.join(extra)}"
    assert main(["eval", "--checkpoint", str(ckpt), "--bag", str(bag), "--out", str(out), "--no-figures", "--quiet",
                 "--scans", str(scans), *extra]) == 0
    return json.loads((out / "metrics.json").read_text())


def test_eval_with_three_scans_records_the_temporal_figures(setup, tmp_path):
    m3, m1 = _eval(setup, 3, tmp_path), _eval(setup, 1, tmp_path)
    assert m3["scans"] == 3 and m1["scans"] == 1
    seq = next(iter(m3["temporal"]))
    t = m3["temporal"][seq]
    assert t["ego_scans_compared"] >= 4  # every scored scan has /odom to compare with
    assert 0 <= m3["ego_velocity_error_median"] < 0.2  # the Doppler fit, odometry withheld, m/s
    assert 0 <= m3["dynamic_precision"] <= 1 and 0 <= m3["dynamic_recall"] <= 1
    # a simulated bag carries the objects' own motion (/eval/radar_motion): every scored scan uses it
    assert m3["dynamic_truth"] == {"objects": t["dynamic_truth"]["objects"], "odometry": 0}
    assert t["dynamic_truth"]["objects"] >= 4
    # the truth and the Doppler detector do not depend on K; the model's input does
    for key in ("dynamic_precision", "dynamic_recall", "ego_velocity_error_median"):
        assert m3[key] == m1[key]
    assert m3["mean"]["rolls_stage1"] != m1["mean"]["rolls_stage1"] and m3["mean"]["raw_radar"] == m1["mean"]["raw_radar"]
    assert m3["reference_scans"] == m1["reference_scans"] == 1
    # --k-scan-references: the reference rows read the same three-scan cloud, the model is unchanged
    r3 = _eval(setup, 3, tmp_path, "--k-scan-references")
    assert r3["reference_scans"] == 3 and r3["mean"]["rolls_stage1"] == m3["mean"]["rolls_stage1"]
    raw1, raw3 = m3["mean"]["raw_radar"], r3["mean"]["raw_radar"]
    # the union of three scans' voxels holds the single scan's: more observed occupied voxels called
    assert raw3["obs_recall"] > raw1["obs_recall"] and raw3["obs_precision"] != raw1["obs_precision"]


def test_eval_default_reports_the_moving_detections_and_their_truth():
    from script_loader import load_script

    mod = load_script("eval_default")
    line = mod.motion_line({"scans": 5, "dynamic_precision": 0.9412, "dynamic_recall": float("nan"),
                            "ego_velocity_error_median": 0.0265, "dynamic_truth": {"objects": 45, "odometry": 0}})
    assert line == ("Moving detections (K = 5, Doppler ego-velocity): precision 0.941, recall -, ego-velocity error "
                    "median 0.026 m/s.")
    old = mod.motion_line({"scans": 1, "dynamic_truth": {"objects": 0, "odometry": 12}})
    assert "12 scans scored against the odometry-compensated Doppler" in old and "simulate them again" in old
