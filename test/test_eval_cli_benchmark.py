"""``scripts/benchmark_paper.py --ci``: the whole paper benchmark (simulate, label, train every
method at equal step budgets, evaluate, acceptance checks) shrunk to about a minute, and run
reuse by config hash."""
import json

from script_loader import load_script


def test_benchmark_ci_end_to_end_and_reuse(tmp_path, capsys):
    bench = load_script("benchmark_paper")
    work = tmp_path / "work"
    assert bench.main(["--ci", "--work", str(work)]) == 0
    out = work / "report"
    res = json.loads((out / "seed_0" / "metrics.json").read_text())
    assert list(res["sequences"]) == ["urban_clear", "loop_clear", "rural_clear", "urban_fog", "urban_smoke"]
    models = {"also_l", "uno_l", "also_r", "uno_r", "rolls_stage1", "rolls_stage1_more", "rolls_stage2",
              "rolls_teacher"}
    methods = models | {m + "_no_input" for m in models} | {"all_occupied", "ground_prior", "raw_radar",
                                                            "raw_radar_smear"}
    assert set(res["mean"]) == methods
    assert all(set(v) == methods for v in res["sequences"].values())
    acc = (out / "acceptance.md").read_text().splitlines()
    checks = [line for line in acc if line.startswith("- **")]
    # 2 x "beats the radar rows", stage2 vs stage1_more and stage1, fog, smoke, the weather drop, the LiDAR gap
    assert len(checks) == 8 and checks[-1].startswith("- **reported** gap to also_l")
    assert all(("**PASS**" in c) or ("**FAIL**" in c) for c in checks[:6])
    assert "raw_radar_smear" in checks[0] and checks[6].startswith("- **reported** radar models' own drop")
    assert "urban_fog/urban_clear: rolls_stage1_more" in checks[6]
    # the navigation table: every row, and one plain line per metric
    assert "| Ground prior |" in "\n".join(acc) and "| Ours-stage2 (no input) |" in "\n".join(acc)
    plain = [line for line in acc if line.startswith("- obs_iou:") or line.startswith("- bev_obstacle_called_free:")]
    assert len(plain) == 2
    assert all(0.0 <= res["mean"]["rolls_stage1"][k] <= 1.0 for k in ("obs_iou", "bev_decided", "ece"))
    timing = json.loads((out / "benchmark.json").read_text())
    assert timing["profile"] == "ci" and timing["times"]["total_s"] > 0
    # equal budgets: B = 2 for the baselines; stage 1 1 step, then 1 more for stage 2 and for stage1_more
    assert timing["budgets"] == {"stage1": 1, "teacher": 2, "also_l": 2, "also_r": 2, "uno_l": 2, "uno_r": 2,
                                 "stage1_more": 1, "stage2": 1}
    assert "acceptance" in res and set(res["acceptance"]) == models
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mean"]["rolls_stage2"]["CD"] == res["mean"]["rolls_stage2"]["CD"]  # one seed: its own numbers
    assert summary["std"]["rolls_stage2"]["CD"] == 0.0
    figs = out / "seed_0" / "figures"
    assert (figs / "stage2_vs_stage1.png").is_file() and (figs / "also_l.png").is_file()
    # same settings again: every run is reused, nothing retrains
    profile = bench.PROFILES["ci"]
    runs = sorted((work / "runs").iterdir())
    before = {p: (p / "last.pt").stat().st_mtime_ns for p in runs}
    capsys.readouterr()
    ckpts = bench.train_all(profile, work / "cache" / "train", work)
    assert set(ckpts) == set(bench.TRAIN_CONFIGS)
    assert {p: (p / "last.pt").stat().st_mtime_ns for p in runs} == before
    assert capsys.readouterr().err.count("reusing") == 8
    # and again: the seed's evaluation is reused too (same checkpoints, bags and density)
    metrics = out / "seed_0" / "metrics.json"
    stamp = metrics.stat().st_mtime_ns
    assert bench.main(["--ci", "--work", str(work)]) == 0
    assert metrics.stat().st_mtime_ns == stamp
    assert "seed 0: reusing" in capsys.readouterr().err
