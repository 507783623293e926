"""The acceptance verdict of ``rolls eval`` from hand-made metric dicts: thresholds, the
reference each ratio is to, pass / fail / not measurable, and the report table."""
import math

import pytest

from rolls_core.eval.acceptance import CRITERIA, acceptance, acceptance_markdown


def rows(**model):
    good = {"obs_iou": 0.6, "obs_free_called_occupied": 0.1, "ece": 0.05, "height_mae": 0.3, "bev_obstacle_f1": 0.6,
            "bev_free_recall": 0.8, "bev_obstacle_called_free": 0.05}
    return {"m": {**good, **model},
            "m_no_input": {"obs_iou": 0.2},
            "all_occupied": {"obs_iou": 0.1, "height_mae": 2.0},
            "ground_prior": {"obs_iou": 0.2, "height_mae": 0.5},
            "raw_radar_smear": {"obs_iou": 0.3, "height_mae": 0.4, "bev_obstacle_f1": 0.3}}


def test_a_model_that_meets_every_criterion_passes_and_names_its_references():
    verdict = acceptance(rows(), ["m"])["m"]
    assert verdict["passed"] is True
    c = verdict["criteria"]
    assert set(c) == {x.name for x in CRITERIA} and len(c) == 8
    # the best of all_occupied 0.1, ground_prior 0.2, raw_radar_smear 0.3 is raw_radar_smear: 1.5 x 0.3
    assert c["obs_iou_vs_references"] == {"metric": "obs_iou", "op": ">=", "value": 0.6,
                                          "threshold": pytest.approx(0.45), "factor": 1.5,
                                          "reference": "raw_radar_smear", "reference_value": 0.3, "passed": True}
    assert c["obs_iou_vs_no_input"]["reference"] == "m_no_input"
    assert c["obs_iou_vs_no_input"]["threshold"] == pytest.approx(0.3)
    assert c["height_mae_vs_ground_prior"]["threshold"] == pytest.approx(0.35)  # 0.7 x 0.5
    assert c["bev_obstacle_f1_vs_raw_radar_smear"]["threshold"] == pytest.approx(0.45)
    assert c["ece"] == {"metric": "ece", "op": "<=", "value": 0.05, "threshold": 0.1, "factor": None,
                        "reference": None, "reference_value": None, "passed": True}


def test_one_failed_criterion_fails_the_model():
    verdict = acceptance(rows(obs_iou=0.4, ece=0.2, height_mae=0.36), ["m"])["m"]
    c = verdict["criteria"]
    assert verdict["passed"] is False
    assert c["obs_iou_vs_references"]["passed"] is False  # 0.4 < 1.5 x 0.3
    assert c["obs_iou_vs_no_input"]["passed"] is True  # 0.4 >= 1.5 x 0.2
    assert c["ece"]["passed"] is False and c["height_mae_vs_ground_prior"]["passed"] is False  # 0.36 > 0.35
    assert [k for k, v in c.items() if v["passed"] is False] == ["obs_iou_vs_references", "ece",
                                                                 "height_mae_vs_ground_prior"]


def test_limits_are_inclusive():
    c = acceptance(rows(obs_free_called_occupied=0.15, bev_free_recall=0.7, bev_obstacle_called_free=0.1),
                   ["m"])["m"]["criteria"]
    assert all(c[k]["passed"] for k in ("obs_free_called_occupied", "bev_free_recall", "bev_obstacle_called_free"))
    assert acceptance(rows(bev_free_recall=0.69), ["m"])["m"]["criteria"]["bev_free_recall"]["passed"] is False


def test_a_missing_reference_or_nan_value_is_not_measurable():
    r = rows(ece=math.nan)
    del r["m_no_input"]
    verdict = acceptance(r, ["m"])["m"]
    c = verdict["criteria"]
    assert c["obs_iou_vs_no_input"]["passed"] is None and c["obs_iou_vs_no_input"]["reference"] == "m_no_input"
    assert math.isnan(c["obs_iou_vs_no_input"]["threshold"]) and c["ece"]["passed"] is None
    assert verdict["passed"] is None  # nothing failed, but not everything could be measured
    r["m"]["ece"] = 0.5
    assert acceptance(r, ["m"])["m"]["passed"] is False  # a failure decides even with gaps


def test_the_report_table_has_one_row_per_criterion_and_an_overall_row():
    md = acceptance_markdown(acceptance(rows(ece=0.2), ["m"]))
    table = [line for line in md.splitlines() if line.startswith("| `m`")]
    assert len(table) == 9
    assert "| `m` | ece <= | 0.200 | 0.100 | fixed | FAIL |" in table
    assert "| `m` | obs_iou >= | 0.600 | 0.450 | 1.5 x `raw_radar_smear` (0.300) | PASS |" in table
    assert table[-1] == "| `m` | **overall** | | | | fails |"
    assert acceptance_markdown({}) == ""
