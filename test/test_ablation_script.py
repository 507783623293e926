"""``scripts/ablation_supervision.py`` (``make ablation``) end to end on one small simulated bag:
four stage-1 runs that differ only in their supervision, two steps each, one report."""
import json

import yaml

from rolls_core.experiments import ensure_cache, steps_done
from script_loader import load_script
from simdata import make_sim_bag

TINY = ["batch_size=2", "model.point_channels=[8]", "model.pool_groups=[2,2,2]", "model.plane_channels=8",
        "model.backbone_channels=[8,16]", "model.tpv_channels=8", "model.occ_hidden=[16]", "loss.rays.samples=256"]


def test_ablation_trains_four_supervisions_and_reports_them(tmp_path):
    bags = tmp_path / "heldout"
    bag = make_sim_bag(bags, frames=4, seed=3)
    cache = ensure_cache([bag], tmp_path / "cache", ["queries.num_queries=256"])
    script = load_script("ablation_supervision")
    work = tmp_path / "work"
    assert script.main(["--cache", str(cache), "--bags", str(bags), "--work", str(work), "--steps", "2",
                        "--max-frames", "1", "--threads", "1", *TINY]) == 0
    for name, (supervision, resample) in script.RUNS.items():
        cfg = yaml.safe_load((work / name / "config.yaml").read_text())
        assert cfg["loss"]["supervision"] == supervision and cfg["data"]["resample_queries"] is resample
        assert steps_done(work / name) == 2
    mean = json.loads((work / "report" / "metrics.json").read_text())["mean"]
    assert set(script.RUNS) <= set(mean) and "raw_radar_smear" in mean
    table = (work / "report" / "summary.md").read_text()
    assert all(f"| `{name}` |" in table for name in script.RUNS)
    # a second call reuses the runs and the report
    before = (work / "report" / "metrics.json").stat().st_mtime_ns
    assert script.main(["--cache", str(cache), "--bags", str(bags), "--work", str(work), "--steps", "2",
                        "--max-frames", "1", "--threads", "1", *TINY]) == 0
    assert (work / "report" / "metrics.json").stat().st_mtime_ns == before
