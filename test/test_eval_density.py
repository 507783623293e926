"""``rolls eval --radar-keep``: a seeded random fraction of each radar scan's points, the same
for every radar row (learned model, raw_radar, raw_radar_smear), the LiDAR untouched."""
import json

import numpy as np
import pytest
import torch

from rolls_core import checkpoint
from rolls_core.cli import main
from rolls_core.errors import RollsError
from rolls_core.eval import baselines
from rolls_core.eval.density import keep_order, kept_count, parse_keep, thin
from rolls_core.grid import GridSpec
from rolls_core.inference import Predictor
from rolls_core.model import ModelConfig, RollsNet
from simdata import make_sim_bag

GRID = GridSpec.from_dict({"x_range": [0, 12.8], "y_range": [-6.4, 6.4], "z_range": [-3, 3], "voxel_size": 0.4})


def test_kept_count_rounds_halves_up_and_parse_keep_checks_each_value():
    assert [kept_count(10, 0.25), kept_count(4, 0.25), kept_count(2000, 0.05), kept_count(7, 1.0)] == [3, 1, 100, 7]
    assert parse_keep("0.05,0.25,1") == (0.05, 0.25, 1.0) and parse_keep(0.5) == (0.5,)
    for bad, words in (("0", "not in"), ("1.5", "not in"), ("a", "not a number"), ("0.5,0.5", "twice")):
        with pytest.raises(RollsError, match=words):
            parse_keep(bad)


def test_thinned_sets_are_nested_and_keep_the_scan_order():
    pts = np.arange(40, dtype=np.float32).reshape(20, 2)
    order = keep_order(20, np.random.default_rng(0))
    quarter, half = thin(pts, 0.25, order), thin(pts, 0.5, order)
    assert len(quarter) == 5 and len(half) == 10 and thin(pts, 1.0, order) is pts
    assert set(quarter[:, 0]) <= set(half[:, 0])  # 25% is a subset of 50%
    assert (np.diff(half[:, 0]) > 0).all()  # original order


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("density")
    torch.manual_seed(0)
    small = ModelConfig(point_channels=(8,), pool_groups=(2, 2, 2), plane_channels=8, backbone_channels=(8, 16),
                        tpv_channels=8, occ_hidden=(16,))
    ckpt = checkpoint.save(root / "s1.pt", RollsNet(small, GRID).eval(), stage="stage1")
    return make_sim_bag(root, frames=3), ckpt


def test_every_radar_row_reads_the_same_thinned_scan(setup, tmp_path, monkeypatch):
    bag, ckpt = setup
    seen = []  # (row kind, points) of every radar-reading call, in call order

    def spy(fn, kind):
        def wrapped(self_or_pts, *args, **kw):
            pts = args[0] if kind == "model" else self_or_pts
            if len(pts):  # the no-input rows predict on an empty scan
                seen.append((kind, np.array(pts[:, :3])))
            return fn(self_or_pts, *args, **kw)
        return wrapped

    monkeypatch.setattr(baselines, "raw_radar_occupancy", spy(baselines.raw_radar_occupancy, "raw"))
    monkeypatch.setattr(Predictor, "predict", spy(Predictor.predict, "model"))
    out = tmp_path / "report"
    assert main(["eval", "--quiet", "--no-figures", "--checkpoint", str(ckpt), "--bag", str(bag), "--out", str(out),
                 "--max-frames", "2", "--radar-keep", "0.25,1"]) == 0
    res = json.loads((out / "metrics.json").read_text())
    # per frame: the model, raw_radar, raw_radar_smear at 25%, then the same three at 100%
    assert [k for k, _ in seen] == ["model", "raw", "raw"] * 4
    counts = res["radar_points_per_frame"]
    for f in range(2):
        quarter, full = seen[6 * f: 6 * f + 3], seen[6 * f + 3: 6 * f + 6]
        assert all(np.array_equal(quarter[0][1], p) for _, p in quarter)
        assert all(np.array_equal(full[0][1], p) for _, p in full)
        n = len(full[0][1])
        assert n > 100 and len(quarter[0][1]) == kept_count(n, 0.25)  # round(N / 4)
        assert {tuple(r) for r in quarter[0][1]} <= {tuple(r) for r in full[0][1]}
        assert counts["0.25"][bag.name][f] == kept_count(n, 0.25) and counts["1"][bag.name][f] == n
    assert res["radar_keep"] == 0.25 and list(res["by_radar_keep"]) == ["0.25", "1"]
    by = res["by_radar_keep"]
    assert res["mean"] == by["0.25"]["mean"] and res["acceptance"] == by["0.25"]["acceptance"]
    # rows that read no radar score the same at both densities; raw radar sees fewer points at 25%
    assert by["0.25"]["mean"]["ground_prior"] == by["1"]["mean"]["ground_prior"]
    assert by["0.25"]["mean"]["raw_radar"]["obs_recall"] < by["1"]["mean"]["raw_radar"]["obs_recall"]
    assert set(res["acceptance"]) == {"rolls_stage1"}
    md = (out / "report.md").read_text()
    assert "Radar points kept: 25% of each scan" in md and "### Radar points kept: 100%" in md
    assert "## Acceptance" in md and "| `rolls_stage1` | **overall** |" in md


def test_the_same_seed_thins_the_same_way(setup, tmp_path):
    bag, _ = setup
    runs = []
    for k in range(2):
        out = tmp_path / f"r{k}"
        assert main(["eval", "--quiet", "--no-figures", "--bag", str(bag), "--out", str(out), "--max-frames", "1",
                     "--radar-keep", "0.05"]) == 0
        runs.append(json.loads((out / "metrics.json").read_text()))
    assert runs[0]["mean"]["raw_radar"] == runs[1]["mean"]["raw_radar"]
    assert runs[0]["radar_keep"] == 0.05 and "by_radar_keep" not in runs[0] and runs[0]["acceptance"] == {}
    # the smear row's half-angle comes from the sensor preset: 2 x the sim preset's 1.5 degrees
    assert runs[0]["methods"]["raw_radar_smear"]["elevation_smear_deg"] == pytest.approx(3.0)
