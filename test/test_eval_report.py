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
