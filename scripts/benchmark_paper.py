#!/usr/bin/env python3
"""The paper's benchmark on simulated data: simulate, label, train every method, evaluate, report.

    .venv/bin/python scripts/benchmark_paper.py [--ci | --quick] [--steps B] [--finetune-steps F] [--seeds N]
        [--radar-keep 1,0.25,0.05] [--work DIR] [--out REPORT]

1. Simulate the training set (clear weather, seeds 1..) and the standard benchmark: one
   sequence per preset in clear weather (urban, loop, rural, seeds 901-903, distinct from
   training) plus urban in fog and in smoke from urban_clear's seed (the same world and drive).
2. ``rolls labels`` the training bags into one cache.
3. For each training seed 0..N-1, train, or reuse, every learned method with the one training
   loop at equal step budgets (:func:`budgets`): also_l, also_r, uno_l, uno_r B steps; stage 1
   B - F steps; from it, stage 2 (with the LiDAR teacher) and the control stage1_more (stage 1's
   loss, no teacher) F steps each. A run lives in ``WORK/runs/<method>-<steps>-<hash>``, the hash
   covering its resolved config (data, sizes, seed, and for a fine-tune its parents' hashes and
   budgets): a changed setting retrains, an unchanged one is reused, an interrupted run resumes.
4. ``rolls eval`` each seed's checkpoints on the benchmark bags -> REPORT/seed_<n>/ (metrics.json
   with the reference rows raw_radar_smear & co. and each model's acceptance verdict, report.md, figures/).
5. The paper-table checks on the mean over seeds, the mean +- std table and the navigation table
   -> REPORT/acceptance.md; the seed statistics -> REPORT/summary.json; the wall time of each
   phase -> REPORT/benchmark.json.

``--ci`` (alias ``--quick``) is the same pipeline shrunk to about a minute (small LiDAR, few
frames, tiny models, a few steps): it tests the plumbing, not the numbers. Profiles are the dicts below.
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
# fog and smoke share urban_clear's seed: the same world and drive, so a model's own drop is measured
EVAL_SEQUENCES = [("urban", "clear", 901), ("loop", "clear", 902), ("rural", "clear", 903),
                  ("urban", "fog", 901), ("urban", "smoke", 901)]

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
        "steps": 400,  # every compared method's budget: also/uno (L and R), stage 1 more, stage 2 in all
        "finetune_steps": 100,  # of which stage 2 fine-tunes (and stage1_more continues) the last ones
        "teacher_steps": 200,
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
        "steps": 2,
        "finetune_steps": 1,
        "teacher_steps": 2,
        "overrides": {"batch_size": 2, "stage2_batch_size": 2},
        "rolls_overrides": ["model.point_channels=[8]", "model.pool_groups=[2,2,2]", "model.plane_channels=8",
                            "model.backbone_channels=[8,16]", "model.tpv_channels=8", "model.occ_hidden=[16]"],
        "baseline_overrides": ["objective_options.network.backbone_channels=[8,16]",
                               "objective_options.network.point_channels=[8]"],
    },
}

# method -> training config; stage1_more and stage 2 come last (they start from stage 1)
TRAIN_CONFIGS = {"stage1": "params/train_stage1.yaml", "teacher": "params/train_teacher.yaml",
                 "also_l": "params/train_also_l.yaml", "also_r": "params/train_also_r.yaml",
                 "uno_l": "params/train_uno_l.yaml", "uno_r": "params/train_uno_r.yaml",
                 "stage1_more": "params/train_stage1.yaml", "stage2": "params/train_stage2.yaml"}
# the report's name of each trained method
ROW_NAMES = {"stage1": "rolls_stage1", "stage1_more": "rolls_stage1_more", "stage2": "rolls_stage2",
             "teacher": "rolls_teacher"}
# the mean-over-sequences metrics of the summary table (mean +- std over seeds)
SUMMARY_METRICS = ("CD", "NFCD", "AR", "L2", "obs_iou", "obs_free_called_occupied", "ece", "bev_obstacle_f1",
                   "bev_free_recall", "bev_obstacle_called_free", "height_mae")


def budgets(profile: dict) -> dict[str, int]:
    """Optimizer steps per trained method: ``steps`` B for also/uno, ``B - F`` for stage 1 (stage
    2's parent), then ``F = finetune_steps`` more for stage 2 (with the teacher) and stage1_more
    (without), so stage 2 and stage1_more end at B like the baselines."""
    b, f = profile["steps"], profile["finetune_steps"]
    if not 0 < f < b:
        raise SystemExit(f"benchmark: need 0 < finetune steps ({f}) < steps ({b})")
    return {"stage1": b - f, "teacher": profile["teacher_steps"], "also_l": b, "also_r": b, "uno_l": b, "uno_r": b,
            "stage1_more": f, "stage2": f}


def log(msg: str) -> None:
    print(f"benchmark: {msg}", file=sys.stderr, flush=True)


def train_all(profile: dict, cache: Path, work: Path, seed: int = 0) -> dict[str, Path]:
    """Train (or reuse) every learned method with training seed ``seed``; returns method -> checkpoint.

    A run's folder is named by its method, step budget and config hash, so a run is reused only
    at exactly its budget (a longer one would break the equal budgets). stage1_more fine-tunes
    stage 1 like stage 2 does (its learning rate and batch size) but with stage 1's loss: the
    teacher is the only difference."""
    from rolls_core.config import load_yaml
    from rolls_core.experiments import run_dir_for, train_or_resume
    from rolls_core.train.loop import CHECKPOINT

    steps = budgets(profile)
    runs: dict[str, Path] = {}
    ov = profile["overrides"]
    stage2 = load_yaml(REPO / TRAIN_CONFIGS["stage2"])  # its fine-tune settings, for stage1_more too
    finetune = ("stage1_more", "stage2")
    for method, config in TRAIN_CONFIGS.items():
        over = [f"data.cache=[{cache}]", "data.val_fraction=0.0", "epochs=100000",
                "num_workers=0", "threads=0", "progress=false", "device=cpu", f"seed={seed}"]
        if method in ("stage1", "teacher", *finetune):
            over += [o for o in profile.get("rolls_overrides", []) if method not in finetune or not o.startswith("optim.")]
        else:
            over += profile.get("baseline_overrides", [])
        if method in finetune:
            over.append(f"init_from={runs['stage1'] / CHECKPOINT}")
            over.append(f"batch_size={ov.get('stage2_batch_size', stage2['batch_size'])}")
        elif "batch_size" in ov:
            over.append(f"batch_size={ov['batch_size']}")
        if method == "stage2":
            over.append(f"objective_options.teacher={runs['teacher'] / CHECKPOINT}")
        if method == "stage1_more":
            over.append(f"optim.lr={stage2['optim']['lr']}")
        # a fine-tune also depends on how far its parents trained: their config hashes and step budgets count
        parents = [(runs[m].name.rsplit("-", 1)[1], steps[m])
                   for m in (("stage1", "teacher") if method == "stage2" else ("stage1",))] if method in finetune else []
        run = run_dir_for(work, f"{method}-{steps[method]}", REPO / config, over, parents)
        runs[method] = train_or_resume(REPO / config, run, over, steps[method],
                                       log=lambda msg, m=method: log(f"{m}: {msg}"))
    return {m: run / CHECKPOINT for m, run in runs.items()}


def acceptance(results: dict) -> list[tuple[str, bool | None, str]]:
    """The paper-table acceptance checks: ``(check, passed or None if not measurable, numbers)``.
    ``results``: ``{"mean": {row: {metric}}, "sequences": {seq: {row: {metric}}}}`` (one run's
    metrics.json, or the mean over seeds)."""
    mean = results["mean"]
    seqs = results["sequences"]

    def cd(m, where=None):
        v = (mean.get(m) if where is None else seqs.get(where, {}).get(m) or {}) or {}
        x = v.get("CD")
        return float(x) if isinstance(x, (int, float)) and math.isfinite(x) else math.nan

    out = []
    radar_rows = ("raw_radar", "raw_radar_smear", "also_r", "uno_r")
    for ours in ("rolls_stage2", "rolls_stage1_more"):
        others = {b: cd(b) for b in radar_rows}
        ok = all(cd(ours) < v for v in others.values())
        out.append((f"{ours} beats {', '.join(radar_rows)} on mean CD (equal step budgets)", ok,
                    f"{ours} {cd(ours):.3f} vs " + ", ".join(f"{k} {v:.3f}" for k, v in others.items())))
    for ref in ("rolls_stage1_more", "rolls_stage1"):
        out.append((f"rolls_stage2 no worse than {ref} on mean CD", cd("rolls_stage2") <= cd(ref),
                    f"stage2 {cd('rolls_stage2'):.3f} vs {ref} {cd(ref):.3f}"))
    for seq in [s for s in seqs if "fog" in s or "smoke" in s]:
        radar = {m: cd(m, seq) for m in ("rolls_stage1_more", "rolls_stage2")}
        lidar = {m: cd(m, seq) for m in ("also_l", "uno_l")}
        ok = all(r <= 0.5 * l for r in radar.values() for l in lidar.values())
        out.append((f"{seq}: radar models' CD <= 0.5x also_l's and uno_l's", ok,
                    ", ".join(f"{k} {v:.3f}" for k, v in {**radar, **lidar}.items())))
    drops = []
    for seq in [s for s in seqs if "fog" in s or "smoke" in s]:
        clear = seq.rsplit("_", 1)[0] + "_clear"  # the same world in clear weather
        if clear in seqs:
            drops.append(f"{seq}/{clear}: " + ", ".join(f"{m} {cd(m, seq) / cd(m, clear):.2f}"
                                                        for m in ("rolls_stage1_more", "rolls_stage2", "also_r", "uno_r")))
    out.append(("radar models' own drop in bad weather, same world (CD ratio, reported)", None, "; ".join(drops)))
    clear = [s for s in seqs if "clear" in s]
    ratios = []
    for seq in clear:
        a = cd("also_l", seq)
        ratios.append(f"{seq}: stage1_more/also_l {cd('rolls_stage1_more', seq) / a:.2f}, "
                      f"stage2/also_l {cd('rolls_stage2', seq) / a:.2f}")
    out.append(("gap to also_l in clear weather (CD ratio, reported)", None, "; ".join(ratios)))
    return out


def reusable_eval(folder: Path, ckpts: dict[str, Path], bags: list[Path], radar_keep: str) -> dict | None:
    """``folder/metrics.json`` when it scored exactly these checkpoints (path and the checkpoint
    file's model id), on these bags and at these densities; else None. Evaluation code changes are
    not detected: ``--re-evaluate`` (or deleting the folder) redoes it."""
    from rolls_core.checkpoint import load
    from rolls_core.eval.density import parse_keep
    from rolls_core.eval.report import read_metrics_json

    path = folder / "metrics.json"
    if not path.exists():
        return None
    try:
        done = read_metrics_json(path)
        methods = done["methods"]
        for m, c in ckpts.items():
            row = methods.get(ROW_NAMES.get(m, m)) or {}
            if row.get("checkpoint") != str(c) or row.get("model_id") != load(c).model_id:
                return None
        keep = parse_keep(radar_keep)
        if len(keep) != 1 or float(done["radar_keep"]) != keep[0] or sorted(done["sequences"]) != sorted(b.name for b in bags):
            return None  # one density per report: a density sweep is evaluated again
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    return done


def over_seeds(runs: list[dict]) -> dict:
    """Mean and std (population; 0 for one seed) over the seeds' ``metrics.json`` results:
    ``{"mean": {row: {metric}}, "std": {row: {metric}}, "sequences": {seq: {row: {metric}}}}``
    (sequences: the seed mean), over the finite values of each number."""
    import numpy as np

    def stats(get) -> tuple[dict, dict]:
        mean, std = {}, {}
        rows = get(runs[0])
        for row, metrics in rows.items():
            mean[row], std[row] = {}, {}
            for k, v in metrics.items():
                if not isinstance(v, (int, float)):
                    continue
                xs = np.array([x for x in (get(r).get(row, {}).get(k) for r in runs)
                               if isinstance(x, (int, float)) and math.isfinite(x)], float)
                mean[row][k] = float(xs.mean()) if xs.size else math.nan
                std[row][k] = float(xs.std()) if xs.size else math.nan
        return mean, std

    mean, std = stats(lambda r: r["mean"])
    seqs = {}
    for seq in runs[0]["sequences"] if runs and "sequences" in runs[0] else ():
        seqs[seq] = stats(lambda r, s=seq: r["sequences"][s])[0]
    return {"mean": mean, "std": std, "sequences": seqs}


def summary_table(stats: dict, n_seeds: int, metrics=SUMMARY_METRICS) -> str:
    """Mean over sequences, mean +- std over the seeds, one row per method."""
    from rolls_core.eval.report import _ordered_methods

    lines = ["| Method | " + " | ".join(metrics) + " |", "|---|" + "---|" * len(metrics)]
    for m in _ordered_methods(stats["mean"]):
        cells = []
        for k in metrics:
            v, sd = stats["mean"][m].get(k, math.nan), stats["std"][m].get(k, math.nan)
            cells.append("-" if not math.isfinite(v) else f"{v:.3f}" + (f" ± {sd:.3f}" if n_seeds > 1 else ""))
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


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
    p.add_argument("--ci", "--quick", action="store_true", help="the reduced pipeline (about a minute)")
    p.add_argument("--work", default=None, help="bags, caches and runs (default: runs/benchmark/<profile>, git-ignored)")
    p.add_argument("--out", default=None, help="report folder (default: WORK/report)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--steps", type=int, default=None,
                   help="every compared method's step budget B (default: the profile's)")
    p.add_argument("--finetune-steps", type=int, default=None,
                   help="of B, the steps stage 2 fine-tunes and stage1_more continues stage 1 (default: the profile's)")
    p.add_argument("--seeds", type=int, default=1, help="training seeds 0..N-1; the summary gives mean ± std")
    p.add_argument("--radar-keep", default="1", help="rolls eval --radar-keep (e.g. 1,0.25,0.05; default 1)")
    p.add_argument("--re-evaluate", action="store_true",
                   help="evaluate every seed again, even where REPORT/seed_<n>/metrics.json already scored the "
                        "same checkpoints on the same bags")
    args = p.parse_args(argv)
    import torch

    from rolls_core.experiments import ensure_bag, ensure_cache

    torch.set_num_threads(args.threads)
    name = "ci" if args.ci else "full"
    profile = dict(PROFILES[name])
    if args.steps is not None:
        profile["steps"] = args.steps
    if args.finetune_steps is not None:
        profile["finetune_steps"] = args.finetune_steps
    if args.seeds < 1:
        raise SystemExit("benchmark: --seeds must be >= 1")
    budgets(profile)  # a bad budget fails before anything is simulated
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
    runs, ckpts = [], {}
    times["train_s"] = times["eval_s"] = 0.0
    for seed in range(args.seeds):
        t = time.perf_counter()
        ckpts[seed] = train_all(profile, cache, work, seed)
        times["train_s"] += time.perf_counter() - t
        t = time.perf_counter()
        specs = [f"{ROW_NAMES.get(m, m)}={c}" for m, c in ckpts[seed].items()]
        done = None if args.re_evaluate else reusable_eval(out / f"seed_{seed}", ckpts[seed], links,
                                                             args.radar_keep)
        if done is not None:
            log(f"seed {seed}: reusing {out / f'seed_{seed}' / 'metrics.json'} (same checkpoints, "
                "bags and densities; --re-evaluate redoes it)")
            runs.append(done)
        else:  # BEV figures above the road: the grid is ground-aligned (road voxels end at z = 0.2 m)
            runs.append(evaluate(specs, links, out / f"seed_{seed}", max_frames=profile["eval_max_frames"],
                                 progress=not args.ci, bev_band=(0.2, 3.0), radar_keep=args.radar_keep))
        times["eval_s"] += time.perf_counter() - t
    times["total_s"] = sum(times.values())

    stats = over_seeds(runs)
    checks = acceptance(stats)
    lines = ["# Acceptance checks", "",
             f"Training seeds: {args.seeds} (0..{args.seeds - 1}); step budget {profile['steps']} for every compared "
             f"method (stage 2 and stage1_more: {profile['steps'] - profile['finetune_steps']} stage-1 steps + "
             f"{profile['finetune_steps']}); checks on the mean over seeds; reports in seed_<n>/.", ""]
    for check, ok, numbers in checks:
        mark = "reported" if ok is None else ("PASS" if ok else "FAIL")
        lines.append(f"- **{mark}** {check}: {numbers}")
    lines += ["", "## Mean over sequences" + (" (mean ± std over seeds)" if args.seeds > 1 else ""), "",
              summary_table(stats, args.seeds), *navigation_lines(runs[0])]
    lines += ["", "Each model's acceptance verdict (navigation, seed 0): "
              + ", ".join(f"`{m}` {({True: 'passes', False: 'fails', None: 'not measurable'})[v['passed']]}"
                          for m, v in runs[0]["acceptance"].items())]
    from rolls_core.eval.report import write_atomic, write_metrics_json

    write_atomic(out / "acceptance.md", "\n".join(lines) + "\n")
    write_metrics_json(out / "summary.json", {"seeds": args.seeds, **stats})
    write_atomic(out / "benchmark.json", json.dumps({"profile": name, "times": times, "threads": args.threads,
                                                     "load_average": os.getloadavg(), "profile_config": profile,
                                                     "budgets": budgets(profile), "seeds": args.seeds,
                                                     "checkpoints": {s: {k: str(v) for k, v in c.items()}
                                                                     for s, c in ckpts.items()}},
                                                    indent=2, default=list) + "\n")
    print("\n".join(lines))
    log(", ".join(f"{k} {v:.0f}" for k, v in times.items()) + f"; report {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
