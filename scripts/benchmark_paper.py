#!/usr/bin/env python3
"""The paper's benchmark on simulated data: simulate, label, train every method, evaluate, report.

    .venv/bin/python scripts/benchmark_paper.py [--ci] [--work DIR] [--out REPORT]

1. Simulate the training set (clear weather, seeds 1..) and the standard benchmark: one
   sequence per preset in clear weather (urban, loop, rural) plus the urban preset in fog and
   in smoke, seeds 900+ (distinct from training).
2. ``rolls labels`` the training bags into one cache.
3. Train, or reuse, every learned method with the one training loop: rolls_stage1, the LiDAR
   teacher, rolls_stage2 (from stage 1 + teacher), also_l, also_r, uno_l, uno_r. A run lives in
   ``WORK/runs/<method>-<hash>``, the hash covering its resolved config (data, sizes, and for
   stage 2 the hashes of the stage-1 and teacher runs) but not its step budget: a changed
   setting retrains, an unchanged one is reused, an interrupted or shorter run resumes.
4. ``rolls eval`` all checkpoints on the benchmark bags -> REPORT/metrics.json, report.md, figures/.
5. The acceptance checks from metrics.json, then the navigation table (every method, the
   reference rows and each model's no-input row) with the metrics where a learned model loses
   to ground_prior or raw_radar_smear -> REPORT/acceptance.md; the wall time of each phase ->
   REPORT/benchmark.json.

``--ci`` is the same pipeline shrunk to about a minute (small LiDAR, few frames, tiny models,
a few steps): it tests the plumbing, not the numbers. Profiles are the dicts below.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# (scenario, weather, seed); names are "<scenario>_<weather>"
EVAL_SEQUENCES = [("urban", "clear", 901), ("loop", "clear", 902), ("rural", "clear", 903),
                  ("urban", "fog", 904), ("urban", "smoke", 905)]

PROFILES = {
    # Sized for the 2-core CI machine (see docs/readme/benchmark.md for the measured time).
    "full": {
        "train_sequences": [("urban", "clear", 1), ("loop", "clear", 2), ("rural", "clear", 3),
                            ("urban", "clear", 4)],
        "train_frames": 40,
        "eval_frames": 20,
        "eval_max_frames": 5,
        "lidar": {},  # the simulator's OS1-128-like default
        "queries": 8192,
        # 5x the first budget (60/40/40/30), which was sized before OMP_WAIT_POLICY=PASSIVE made a
        # step ~7x cheaper on this loaded machine; runs with a smaller budget resume to this one
        "steps": {"stage1": 300, "teacher": 200, "stage2": 200, "also_l": 150, "also_r": 150, "uno_l": 150,
                  "uno_r": 150},
        "overrides": {},
        # a short budget: lr 1e-3 instead of the paper's 4e-4 (stage 2 keeps its 1e-4)
        "rolls_overrides": ["optim.lr=1e-3"],
        "baseline_overrides": ["optim.lr=1e-3"],
    },
    "ci": {
        "train_sequences": [("urban", "clear", 1), ("loop", "clear", 2)],
        "train_frames": 3,
        "eval_frames": 2,
        "eval_max_frames": 1,
        "lidar": {"beams": 32, "azimuth_steps": 256},
        "queries": 1024,
        "steps": {"stage1": 2, "teacher": 2, "stage2": 2, "also_l": 2, "also_r": 2, "uno_l": 2, "uno_r": 2},
        "overrides": {"batch_size": 2, "stage2_batch_size": 2},
        "rolls_overrides": ["model.point_channels=[8]", "model.pool_groups=[2,2,2]", "model.plane_channels=8",
                            "model.backbone_channels=[8,16]", "model.tpv_channels=8", "model.occ_hidden=[16]"],
        "baseline_overrides": ["objective_options.network.backbone_channels=[8,16]",
                               "objective_options.network.point_channels=[8]"],
    },
}

# method -> training config; stage 2 comes last (it needs stage 1 and the teacher)
TRAIN_CONFIGS = {"stage1": "params/train_stage1.yaml", "teacher": "params/train_teacher.yaml",
                 "also_l": "params/train_also_l.yaml", "also_r": "params/train_also_r.yaml",
                 "uno_l": "params/train_uno_l.yaml", "uno_r": "params/train_uno_r.yaml",
                 "stage2": "params/train_stage2.yaml"}


def log(msg: str) -> None:
    print(f"benchmark: {msg}", file=sys.stderr, flush=True)


def train_all(profile: dict, cache: Path, work: Path) -> dict[str, Path]:
    """Train (or reuse) every learned method; returns method -> checkpoint."""
    from rolls_core.experiments import run_dir_for, train_or_resume
    from rolls_core.train.loop import CHECKPOINT

    runs: dict[str, Path] = {}
    ov = profile["overrides"]
    for method, config in TRAIN_CONFIGS.items():
        steps = profile["steps"][method]
        over = [f"data.cache=[{cache}]", "data.val_fraction=0.0", "epochs=100000",
                "num_workers=0", "threads=0", "progress=false", "device=cpu"]
        if method in ("stage1", "teacher", "stage2"):
            over += [o for o in profile.get("rolls_overrides", []) if method != "stage2" or not o.startswith("optim.")]
        else:
            over += profile.get("baseline_overrides", [])
        if method == "stage2":
            over += [f"init_from={runs['stage1'] / CHECKPOINT}",
                     f"objective_options.teacher={runs['teacher'] / CHECKPOINT}"]
            if "stage2_batch_size" in ov:
                over.append(f"batch_size={ov['stage2_batch_size']}")
        elif "batch_size" in ov:
            over.append(f"batch_size={ov['batch_size']}")
        # stage 2 also depends on how far its parents trained: their config hashes and step budgets count
        parents = ([(runs[m].name.rsplit("-", 1)[1], profile["steps"][m]) for m in ("stage1", "teacher")]
                   if method == "stage2" else [])
        run = run_dir_for(work, method, REPO / config, over, parents)
        runs[method] = train_or_resume(REPO / config, run, over, steps, log=lambda msg, m=method: log(f"{m}: {msg}"))
    return {m: run / CHECKPOINT for m, run in runs.items()}


def acceptance(results: dict) -> list[tuple[str, bool | None, str]]:
    """The benchmark's acceptance checks: ``(check, passed or None if not measurable, numbers)``."""
    mean = results["mean"]
    seqs = results["sequences"]

    def cd(m, where=None):
        v = (mean.get(m) if where is None else seqs.get(where, {}).get(m) or {}) or {}
        x = v.get("CD")
        return float(x) if isinstance(x, (int, float)) and math.isfinite(x) else math.nan

    out = []
    for ours in ("rolls_stage1", "rolls_stage2"):
        others = {b: cd(b) for b in ("raw_radar", "also_r", "uno_r")}
        ok = all(cd(ours) < v for v in others.values())
        out.append((f"{ours} beats raw_radar, also_r, uno_r on mean CD", ok,
                    f"{ours} {cd(ours):.3f} vs " + ", ".join(f"{k} {v:.3f}" for k, v in others.items())))
    out.append(("rolls_stage2 no worse than rolls_stage1 on mean CD", cd("rolls_stage2") <= cd("rolls_stage1"),
                f"stage2 {cd('rolls_stage2'):.3f} vs stage1 {cd('rolls_stage1'):.3f}"))
    for seq in [s for s in seqs if "fog" in s or "smoke" in s]:
        radar = {m: cd(m, seq) for m in ("rolls_stage1", "rolls_stage2")}
        lidar = {m: cd(m, seq) for m in ("also_l", "uno_l")}
        ok = all(r < l for r in radar.values() for l in lidar.values())
        out.append((f"{seq}: radar models beat also_l and uno_l on CD", ok,
                    ", ".join(f"{k} {v:.3f}" for k, v in {**radar, **lidar}.items())))
    clear = [s for s in seqs if "clear" in s]
    ratios = []
    for seq in clear:
        a = cd("also_l", seq)
        ratios.append(f"{seq}: stage1/also_l {cd('rolls_stage1', seq) / a:.2f}, stage2/also_l {cd('rolls_stage2', seq) / a:.2f}")
    out.append(("gap to also_l in clear weather (CD ratio, reported)", None, "; ".join(ratios)))
    return out


def navigation_lines(results: dict) -> list[str]:
    """The navigation table (mean over sequences, every row) and, per metric, where a learned
    model loses to ground_prior or raw_radar_smear."""
    from rolls_core.eval.navigation import NAV_METRICS
    from rolls_core.eval.report import losses, metric_table

    metrics = NAV_METRICS + (("obs_gt_iou",) if any("obs_gt_iou" in m for m in results["mean"].values()) else ())
    learned = [name for name, info in results["methods"].items() if "checkpoint" in info]
    return ["## Navigation (mean over sequences; metrics in report.md)", "", metric_table(results["mean"], metrics),
            "Where a learned model loses to `ground_prior` or `raw_radar_smear`:", "",
            *losses(results["mean"], learned, metrics)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ci", action="store_true", help="the reduced pipeline (about a minute)")
    p.add_argument("--work", default=None, help="bags, caches and runs (default: runs/benchmark/<profile>, git-ignored)")
    p.add_argument("--out", default=None, help="report folder (default: WORK/report)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = p.parse_args(argv)
    import torch

    from rolls_core.experiments import ensure_bag, ensure_cache

    torch.set_num_threads(args.threads)
    name = "ci" if args.ci else "full"
    profile = PROFILES[name]
    work = Path(args.work or REPO / "runs" / "benchmark" / name)
    out = Path(args.out or work / "report")
    work.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    t = time.perf_counter()
    # bags named by their config hash: another profile's settings simulate other bags
    sim = {"lidar": profile["lidar"]}
    train_bags = [ensure_bag(s, work / "bags", profile["train_frames"], sim, prefix="train_", hashed=True, log=log)
                  for s in profile["train_sequences"]]
    eval_bags = [ensure_bag(s, work / "bags", profile["eval_frames"], sim, prefix="eval_", hashed=True, log=log)
                 for s in EVAL_SEQUENCES]
    times["simulate_s"] = time.perf_counter() - t

    t = time.perf_counter()
    cache = ensure_cache(train_bags, work / "cache" / "train", [f"queries.num_queries={profile['queries']}"])
    times["labels_s"] = time.perf_counter() - t

    t = time.perf_counter()
    ckpts = train_all(profile, cache, work)
    times["train_s"] = time.perf_counter() - t

    from rolls_core.eval.cli import evaluate

    # evaluation sequences are named after their preset and weather
    named = work / "eval_bags"
    named.mkdir(exist_ok=True)
    links = []
    for (scenario, weather, _), bag in zip(EVAL_SEQUENCES, eval_bags):
        link = named / f"{scenario}_{weather}"
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(bag.resolve())
        links.append(link)
    t = time.perf_counter()
    specs = [f"{'rolls_' + m if m in ('stage1', 'stage2', 'teacher') else m}={c}" for m, c in ckpts.items()]
    # BEV figures above the road: the simulated LiDAR sits 1.85 m over it (road voxels end at z = -1.4 m)
    results = evaluate(specs, links, out, max_frames=profile["eval_max_frames"], progress=not args.ci,
                       bev_band=(-1.4, 3.0))
    times["eval_s"] = time.perf_counter() - t
    times["total_s"] = sum(times.values())

    checks = acceptance(results)
    lines = ["# Acceptance checks", ""]
    for check, ok, numbers in checks:
        mark = "reported" if ok is None else ("PASS" if ok else "FAIL")
        lines.append(f"- **{mark}** {check}: {numbers}")
    lines += ["", *navigation_lines(results)]
    from rolls_core.eval.report import write_atomic

    write_atomic(out / "acceptance.md", "\n".join(lines) + "\n")
    write_atomic(out / "benchmark.json", json.dumps({"profile": name, "times": times, "threads": args.threads,
                                                     "load_average": os.getloadavg(), "profile_config": profile,
                                                     "checkpoints": {k: str(v) for k, v in ckpts.items()}},
                                                    indent=2, default=list) + "\n")
    print("\n".join(lines))
    log(", ".join(f"{k} {v:.0f}" for k, v in times.items()) + f"; report {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
