"""``scripts/downstream_transfer.py --ci``: the pre-trained vs scratch protocol shrunk to
seconds (simulate, label, pre-train, fine-tune both inits per task and seed, score held-out
checkpoints, report), and run reuse."""
import json

from script_loader import load_script


def test_transfer_ci_end_to_end_and_reuse(tmp_path, capsys):
    dt = load_script("downstream_transfer")
    work = tmp_path / "work"
    assert dt.main(["--ci", "--work", str(work), "--jobs", "2"]) == 0
    out = work / "report"
    res = json.loads((out / "transfer.json").read_text())
    prof = dt.PROFILES["ci"]
    assert set(res["verdict"]) == {"plain"} and set(res["verdict"]["plain"]) == {"bev_seg", "occ_pred"}
    for task in ("bev_seg", "occ_pred"):
        for init in ("pretrained", "scratch"):
            assert sorted(res["scores"]["plain"][task][init]) == [str(s) for s in prof["seeds"]]
            for points in res["scores"]["plain"][task][init].values():
                assert points[-1]["step"] == 2  # the budget; scored at every epoch's checkpoint
                assert 0.0 <= points[-1]["miou"] <= 1.0 and "vehicle_iou" in points[-1]
        v = res["verdict"]["plain"][task]
        assert v["seeds"] == 2 and 0 <= v["seed_wins"] <= 2
        assert abs(v["difference"] - (v["pretrained_mean"] - v["scratch_mean"])) < 1e-12
        assert v["passed"] == (v["difference"] > 0 and v["seed_wins"] == 2)  # 2 seeds: both must win
        assert v["budgets"] == 2 and len(v["curve"]["pretrained"]) == 2  # one step per epoch: scored at steps 1 and 2
    md = (out / "transfer.md").read_text()
    assert md.count("| `bev_seg` |") == 2 and ("**PASS** `occ_pred`" in md or "**FAIL** `occ_pred`" in md)
    assert (out / "transfer_curves.png").stat().st_size > 10_000
    # the pre-trained runs start from the stage-1 run's weights, the scratch runs do not
    from rolls_core.config import load_yaml

    def one_run(prefix):
        (run,) = [d for d in (work / "runs").glob(prefix + "-*") if d.is_dir()]
        return run

    stage1, pre, scratch = one_run("stage1"), one_run("bev_seg_pretrained_s0"), one_run("bev_seg_scratch_s0")
    assert load_yaml(pre / "config.yaml")["init_from"] == str(stage1 / "last.pt")
    assert load_yaml(scratch / "config.yaml")["init_from"] is None
    # again: every run is reused (nothing retrains), scores come from their cache files
    before = {p: p.stat().st_mtime_ns for p in (work / "runs").glob("*/last.pt")}
    capsys.readouterr()
    assert dt.main(["--ci", "--work", str(work)]) == 0
    assert {p: p.stat().st_mtime_ns for p in (work / "runs").glob("*/last.pt")} == before
    assert capsys.readouterr().err.count("transfer: reusing") == len(before)
