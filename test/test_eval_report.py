"""metrics.json and the paper-layout table."""
import json
import math

import pytest

from rolls_core.errors import RollsError
from rolls_core.eval.report import build_results, markdown_table, write_metrics_json


def results():
    per_seq = {
        "urban_clear": {"rolls_stage1": {"CD": 1.0, "NFCD": 0.5, "AR": 0.10, "L2": 2.0},
                        "raw_radar": {"CD": 4.0, "NFCD": math.nan, "AR": 0.40, "L2": 9.0}},
        "urban_fog": {"rolls_stage1": {"CD": 3.0, "NFCD": 1.5, "AR": 0.30, "L2": 4.0},
                      "raw_radar": {"CD": 2.0, "NFCD": 2.5, "AR": 0.50, "L2": 8.0}},
    }
    return build_results(per_seq)


def test_mean_over_sequences():
    r = results()
    assert r["mean"]["rolls_stage1"] == pytest.approx({"CD": 2.0, "NFCD": 1.0, "AR": 0.2, "L2": 3.0, "sequences": 2})
    assert r["mean"]["raw_radar"]["NFCD"] == pytest.approx(2.5)  # the NaN sequence is left out


def test_table_rows_in_paper_order_best_in_bold():
    lines = markdown_table(results(), digits=2).splitlines()
    assert lines[0].startswith("| Method | urban_clear CD | urban_clear NFCD |")
    assert lines[0].endswith("mean AR | mean L2 |")
    # Paper order: raw radar before ours; urban_fog CD: raw_radar (2.00) is best.
    assert lines[2] == ("| Raw radar | 4.00 | - | 0.40 | 9.00 | **2.00** | 2.50 | 0.50 | 8.00 "
                        "| 3.00 | 2.50 | 0.45 | 8.50 |")
    assert lines[3] == ("| Ours-stage1 | **1.00** | **0.50** | **0.10** | **2.00** | 3.00 | **1.50** | **0.30** "
                        "| **4.00** | **2.00** | **1.00** | **0.20** | **3.00** |")
    with pytest.raises(RollsError, match="sequences"):
        markdown_table({"mean": {}})


def test_metrics_json_is_strict_json_with_null_for_nan(tmp_path):
    out = write_metrics_json(tmp_path / "metrics.json", results())
    data = json.loads(out.read_text())
    assert data["sequences"]["urban_clear"]["raw_radar"]["NFCD"] is None
    assert data["mean"]["rolls_stage1"]["CD"] == 2.0
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_navigation_table_and_the_plain_losses_lines():
    from rolls_core.eval.report import losses, metric_table

    mean = {"rolls_stage1": {"obs_iou": 0.15, "ece": 0.30, "height_mae": 0.5},
            "ground_prior": {"obs_iou": 0.30, "ece": 0.10, "height_mae": math.nan},
            "raw_radar_smear": {"obs_iou": 0.10, "ece": 0.20, "height_mae": 0.4},
            "rolls_stage1_no_input": {"obs_iou": 0.11, "ece": 0.4, "height_mae": 0.9}}
    keys = ("obs_iou", "ece", "height_mae")
    table = metric_table(mean, keys).splitlines()
    # the model, then the reference rows, then the no-input row; higher obs_iou and lower ece win
    assert [row.split(" | ")[0] for row in table[2:]] == ["| Ours-stage1", "| Ground prior", "| Raw radar + smear",
                                                         "| Ours-stage1 (no input)"]
    assert table[3] == "| Ground prior | **0.300** | **0.100** | - |"
    lines = losses(mean, ["rolls_stage1"], keys)
    assert lines == ["- obs_iou: `rolls_stage1` (0.150) loses to `ground_prior` (0.300)",
                     "- ece: `rolls_stage1` (0.300) loses to `ground_prior` (0.100) and `raw_radar_smear` (0.200)",
                     "- height_mae: `rolls_stage1` (0.500) loses to `raw_radar_smear` (0.400)"]
    assert losses(mean, ["rolls_stage1_no_input"], ("height_mae",)) == [
        "- height_mae: `rolls_stage1_no_input` (0.900) loses to `raw_radar_smear` (0.400)"]
    assert losses({"m": {"ece": 0.0}, "ground_prior": {"ece": 0.1}}, ["m"], ("ece",)) == [
        "- ece: no learned model loses to `ground_prior` or `raw_radar_smear`"]
