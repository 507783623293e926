"""``scripts/benchmark_paper.py --ci``: the whole paper benchmark (simulate, label, train every
method, evaluate, acceptance checks) shrunk to about a minute, and run reuse by config hash."""
import json

from script_loader import load_script


def test_benchmark_ci_end_to_end_and_reuse(tmp_path, capsys):
    bench = load_script("benchmark_paper")
    work = tmp_path / "work"
    assert bench.main(["--ci", "--work", str(work)]) == 0
    out = work / "report"
    res = json.loads((out / "metrics.json").read_text())
    assert list(res["sequences"]) == ["urban_clear", "loop_clear", "rural_clear", "urban_fog", "urban_smoke"]
    models = {"also_l", "uno_l", "also_r", "uno_r", "rolls_stage1", "rolls_stage2", "rolls_teacher"}
    methods = models | {m + "_no_input" for m in models} | {"all_occupied", "ground_prior", "raw_radar",
                                                            "raw_radar_smear"}
    assert set(res["mean"]) == methods
    assert all(set(v) == methods for v in res["sequences"].values())
    acc = (out / "acceptance.md").read_text().splitlines()
    checks = [line for line in acc if line.startswith("- **")]
    # 2 x "beats the radar baselines", stage2 vs stage1, fog, smoke, the clear-weather ratio
    assert len(checks) == 6 and checks[-1].startswith("- **reported** gap to also_l")
    assert all(("**PASS**" in c) or ("**FAIL**" in c) for c in checks[:5])
    # the navigation table: every row, and one plain line per metric
    assert "| Ground prior |" in "\n".join(acc) and "| Ours-stage2 (no input) |" in "\n".join(acc)
    plain = [line for line in acc if line.startswith("- obs_iou:") or line.startswith("- bev_obstacle_called_free:")]
    assert len(plain) == 2
    assert all(0.0 <= res["mean"]["rolls_stage1"][k] <= 1.0 for k in ("obs_iou", "bev_decided", "ece"))
    timing = json.loads((out / "benchmark.json").read_text())
    assert timing["profile"] == "ci" and timing["times"]["total_s"] > 0
    assert (out / "figures" / "stage2_vs_stage1.png").is_file() and (out / "figures" / "also_l.png").is_file()
    # same settings again: every run is reused, nothing retrains
    profile = bench.PROFILES["ci"]
    runs = sorted((work / "runs").iterdir())
    before = {p: (p / "last.pt").stat().st_mtime_ns for p in runs}
    capsys.readouterr()
    ckpts = bench.train_all(profile, work / "cache" / "train", work)
    assert set(ckpts) == set(bench.TRAIN_CONFIGS)
    assert {p: (p / "last.pt").stat().st_mtime_ns for p in runs} == before
    assert capsys.readouterr().err.count("reusing") == 7
