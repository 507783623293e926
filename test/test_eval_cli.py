"""``rolls eval`` on tiny simulated bags: the report files and schema, the protocol's inputs
(clean scan for the rays, radar / degraded LiDAR as inputs), errors as one line."""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from rolls_core import checkpoint
from rolls_core.cli import main
from rolls_core.config import from_dict
from rolls_core.data import LabelsConfig
from rolls_core.data.bags import iter_paired_scans
from rolls_core.labels.frame import occupancy_gt
from rolls_core.eval.baselines import raw_radar_occupancy
from rolls_core.eval.metrics import FrameMetrics, evaluate_frame
from rolls_core.grid import GridSpec
from rolls_core.model import ModelConfig, RollsNet
from rolls_core.model.voxel_net import VoxelNetConfig, VoxelOccNet
from simdata import make_sim_bag

REPO = Path(__file__).resolve().parents[1]
GRID = GridSpec.from_dict({"x_range": [0, 12.8], "y_range": [-6.4, 6.4], "z_range": [-3, 3], "voxel_size": 0.4})
NET = {"point_channels": [8], "bev_channels": 8, "backbone_channels": [8, 16], "feature_channels": 8,
       "decoder_hidden": [16]}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    bags = [make_sim_bag(root, weather=w, frames=3) for w in ("clear", "fog")]
    torch.manual_seed(0)
    small = ModelConfig(point_channels=(8,), pool_groups=(2, 2, 2), plane_channels=8, backbone_channels=(8, 16),
                        tpv_channels=8, occ_hidden=(16,))
    s1 = checkpoint.save(root / "s1.pt", RollsNet(small, GRID).eval(), stage="stage1")
    also = VoxelOccNet(ModelConfig(input_key="lidar"), from_dict(VoxelNetConfig, NET), GRID).eval()
    also_l = checkpoint.save(root / "also_l.pt", also, stage="also",
                             extra={"train_config": {"objective_options": {"network": NET}}})
    return {"root": root, "bags": bags, "ckpts": [s1, also_l]}


def test_eval_writes_metrics_report_and_figures(setup, tmp_path):
    out = tmp_path / "report"
    args = ["eval", "--quiet"] + sum((["--checkpoint", str(c)] for c in setup["ckpts"]), [])
    args += sum((["--bag", str(b)] for b in setup["bags"]), []) + ["--out", str(out)]
    assert main(args) == 0
    res = json.loads((out / "metrics.json").read_text())
    seqs = [b.name for b in setup["bags"]]
    assert list(res["sequences"]) == seqs
    rows = {"rolls_stage1", "also_l", "raw_radar", "all_occupied", "ground_prior", "raw_radar_smear",
            "rolls_stage1_no_input", "also_l_no_input"}
    for seq in seqs:
        assert set(res["sequences"][seq]) == rows
        for m in res["sequences"][seq].values():
            assert m["frames"] == 3
            for k in ("CD", "NFCD", "AR", "L2", "IoU"):
                assert m[k] is None or (isinstance(m[k], float) and m[k] >= 0), (k, m[k])
            assert m["CD"] is not None and m["L2"] is not None
    assert set(res["mean"]) == rows
    for method, m in res["mean"].items():
        vals = [res["sequences"][s][method]["L2"] for s in seqs]
        assert math.isclose(m["L2"], sum(vals) / 2, rel_tol=1e-12)  # each sequence weighs one
    assert res["methods"]["also_l"]["input"] == "lidar" and res["methods"]["rolls_stage1"]["stage"] == "stage1"
    md = (out / "report.md").read_text()
    assert "| Method |" in md and "Raw radar" in md and "ALSO-L" in md and "Ours-stage1" in md
    header = next(line for line in md.splitlines() if line.startswith("| Method |"))
    assert header.count("|") == 1 + 4 * 3 + 1  # (2 sequences + mean) x 4 metrics
    assert f"| {seqs[0]} CD | {seqs[0]} NFCD |" in header and header.endswith("| mean L2 |")
    assert "**" in md  # the best value of each column is bold
    figs = sorted(p.name for p in (out / "figures").iterdir())
    assert figs == ["also_l.png", "also_l_grid.png", "raw_radar.png", "raw_radar_smear.png", "rolls_stage1.png",
                    "rolls_stage1_grid.png"]
    for f in figs:
        assert (out / "figures" / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp folder left


def test_raw_radar_numbers_follow_the_protocol(setup, tmp_path):
    """The CLI's raw_radar numbers on the fog bag equal the protocol computed here by hand from
    the bag: radar scan as input, rays of the *clean* scan, GT IoU; the fog scan gives others."""
    fog = setup["bags"][1]
    out = tmp_path / "r"
    assert main(["eval", "--quiet", "--no-figures", "--bag", str(fog), "--out", str(out)]) == 0
    got = json.loads((out / "metrics.json").read_text())["sequences"][fog.name]["raw_radar"]
    grid = GridSpec()  # no checkpoint: the default grid
    cfg = from_dict(LabelsConfig, {})
    clean_cfg = from_dict(LabelsConfig, {"data": {"lidar_topic": "/lidar/points_clean"}})
    clean = {s.index: s.lidar for s in iter_paired_scans(fog, clean_cfg)}
    fm, fm_fog = FrameMetrics(), FrameMetrics()
    for scan in iter_paired_scans(fog, cfg):
        occ = raw_radar_occupancy(scan.radar, grid)
        rays = clean[scan.index]
        # rays from the LiDAR's mounting position in the base frame (the default grid's frame)
        np.testing.assert_allclose(scan.lidar_origin, [1.1, 0.0, 1.85], atol=1e-9)
        fm.add(evaluate_frame(occ, grid, scan.lidar_origin, rays[grid.in_bounds(rays)], occupancy_gt(scan.gt, grid)[0]))
        fm_fog.add(evaluate_frame(occ, grid, scan.lidar_origin, scan.lidar))
    want, fog_rays = fm.summary(), fm_fog.summary()
    for k in ("CD", "NFCD", "AR", "L2", "IoU"):
        assert math.isclose(got[k], want[k], rel_tol=1e-9), k
    assert not math.isclose(got["L2"], fog_rays["L2"], rel_tol=1e-3)  # the fog scan would score differently


def test_bad_checkpoint_is_one_line_error(setup, tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    r = subprocess.run([sys.executable, "-m", "rolls_core.cli", "eval", "--checkpoint", str(bad), "--bag",
                        str(setup["bags"][0]), "--out", str(tmp_path / "out")], capture_output=True, text=True,
                       cwd=REPO)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rolls eval: error: ") and "bad.pt" in lines[0], r.stderr
    assert not (tmp_path / "out").exists()


def test_other_user_errors(setup, tmp_path):
    from rolls_core.errors import RollsError
    from rolls_core.eval.cli import evaluate

    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "notes.txt").write_text("mine")
    with pytest.raises(RollsError, match="not an earlier rolls eval report"):
        evaluate([], setup["bags"][:1], tmp_path / "taken")
    with pytest.raises(RollsError, match="not found"):
        evaluate([], [tmp_path / "nope"], tmp_path / "o")
    with pytest.raises(RollsError, match=r"--methods: \['uno_r'\] not given"):
        evaluate([str(c) for c in setup["ckpts"]], setup["bags"][:1], tmp_path / "o", methods=["uno_r"])
    with pytest.raises(RollsError, match="no evaluation LiDAR topic '/nope'"):
        evaluate([], setup["bags"][:1], tmp_path / "o", eval_topic="/nope")


def test_a_model_row_is_cut_at_the_reach_of_a_full_detection_list():
    """The eval's model rows take the node's rule: the current scan (age 0 of the K-scan input)
    filled the sensor's detection list, so the grid is cut at that list's reach."""
    from dataclasses import replace

    from rolls_core.eval.cli import _predictor_fn
    from rolls_core.eval.navigation import NavScene
    from test_node_support import FakePredictor

    pred = FakePredictor()
    predict = _predictor_fn(pred)
    g = pred.grid
    scene = NavScene(np.zeros(3), np.zeros(3), np.ones(g.bev_shape, bool), np.zeros(g.bev_shape), 0.0, "grid",
                     pred.fov, detection_limit=3, power_floor_db=8.8)
    pts = np.zeros((5, 6), np.float32)
    pts[:, 3] = [28.8, 30.0, 40.0, 1.0, 1.0]  # the current scan's 3 points, 20 dB over the floor at the weakest
    pts[3:, 5] = 0.2  # two points of an older scan: neither counted nor the weakest
    predict(pts, scene)
    assert pred.reach_m == pytest.approx(pred.fov.max_range_m / 10)
    predict(pts[1:], scene)  # 2 current points: the list was not full
    assert pred.reach_m is None
    predict(pts, replace(scene, detection_limit=0))  # a sensor without a known limit
    assert pred.reach_m is None
