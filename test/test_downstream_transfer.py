"""``scripts/downstream_transfer.py --ci``: the pre-trained vs scratch protocol of issue 8 shrunk to
seconds (simulate, label, pre-train, fine-tune both inits per task and seed, score held-out
checkpoints, report), and run reuse."""
import importlib.util
import json
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def load_script():
    spec = importlib.util.spec_from_file_location("downstream_transfer", REPO / "scripts" / "downstream_transfer.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_transfer_ci_end_to_end_and_reuse(tmp_path, capsys):
    dt = load_script()
    work = tmp_path / "work"
    assert dt.main(["--ci", "--work", str(work), "--jobs", "2"]) == 0
    out = work / "report"
    res = json.loads((out / "transfer.json").read_text())
    prof = dt.PROFILES["ci"]
    assert set(res["verdict"]) == {"bev_seg", "occ_pred"}
    for task in ("bev_seg", "occ_pred"):
        for init in ("pretrained", "scratch"):
            assert sorted(res["scores"][task][init]) == [str(s) for s in prof["seeds"]]
            for points in res["scores"][task][init].values():
                assert points[-1]["step"] == 2  # the budget; scored at every epoch's checkpoint
                assert 0.0 <= points[-1]["miou"] <= 1.0 and "vehicle_iou" in points[-1]
        v = res["verdict"][task]
        assert v["seeds"] == 2 and 0 <= v["seed_wins"] <= 2
        assert abs(v["difference"] - (v["pretrained_mean"] - v["scratch_mean"])) < 1e-12
        assert v["passed"] == (v["difference"] > 0 and v["seed_wins"] == 2)  # 2 seeds: both must win
        assert v["budgets"] == 2 and len(v["curve"]["pretrained"]) == 2  # one step per epoch: scored at steps 1 and 2
    md = (out / "transfer.md").read_text()
    assert md.count("| `bev_seg` |") == 2 and ("**PASS** `occ_pred`" in md or "**FAIL** `occ_pred`" in md)
    assert (out / "transfer_curves.png").stat().st_size > 10_000
    # the pre-trained runs start from the stage-1 run's weights, the scratch runs do not
    from rolls_core.config import load_yaml

    cfg = load_yaml(work / "runs" / "bev_seg_pretrained_s0" / "config.yaml")
    assert cfg["init_from"] == str(work / "runs" / "stage1" / "last.pt")
    assert load_yaml(work / "runs" / "bev_seg_scratch_s0" / "config.yaml")["init_from"] is None
    # again: every run is reused (nothing retrains), scores come from their cache files
    before = {p: p.stat().st_mtime_ns for p in (work / "runs").glob("*/last.pt")}
    capsys.readouterr()
    assert dt.main(["--ci", "--work", str(work)]) == 0
    assert {p: p.stat().st_mtime_ns for p in (work / "runs").glob("*/last.pt")} == before
    assert capsys.readouterr().err.count("transfer: reusing") == len(before)
