#!/usr/bin/env python3
"""Does occupancy pre-training help the downstream tasks? Pre-trained vs scratch, on held-out data.

    .venv/bin/python scripts/downstream_transfer.py [--ci] [--work DIR] [--bags DIR] [--jobs N]

The paper's claim (section III.D, IV.E): the stage-1 occupancy network, trained with LiDAR as the
only supervision, is a representation that transfers to BEV segmentation and semantic
occupancy with little fine-tuning. The protocol here, on simulated data:

1. bags (``--bags``, default ``runs/default/bags``, shared with ``make train-default``; missing
   ones are simulated): a pre-training set (12 sequences: urban / loop / rural x clear / fog x
   2 seeds, 1,236 radar frames), a labelled set (urban / loop / rural, 25 frames each: semantic
   labels are scarce on a real robot, LiDAR pseudo labels are free) and six held-out sequences
   (other seeds, never trained on, 150 frames);
2. ``rolls labels`` each set into a cache (near-field grid x [0, 25.6) y [-12.8, 12.8) z [-3, 3)
   at 0.4 m, to keep every run to minutes on 2 CPU cores);
3. stage 1 (``params/train_stage1.yaml``: LiDAR pseudo labels only, no semantic label) on the
   pre-training set;
4. for each task (``bev_seg``, ``occ_pred``) and seed: fine-tune from the stage-1 weights
   (``pretrained``) and from a random initialisation (``scratch``) with the same config, data,
   seed and step budget, backbone trainable in both;
5. score every run's checkpoints (each few epochs: the learning curve, and the last) on the
   held-out frames with ``rolls_core.eval.downstream.evaluate_downstream`` (pooled per-class IoU,
   mIoU over classes 1..6, vehicle IoU) -> ``REPORT/transfer.md``, ``transfer.json``,
   ``transfer_curves.png``.

Runs are reused when their ``last.pt`` reached the budget (delete ``WORK/runs/X`` to redo one).
``--ci`` is the same pipeline shrunk to well under a minute (tiny bags, model and budgets): it
tests the plumbing, not the numbers.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

NEAR_FIELD = ["grid.x_range=[0,25.6]", "grid.y_range=[-12.8,12.8]", "grid.z_range=[-3,3]", "grid.voxel_size=0.4"]
# seed 100 + 6 r + i gives the names of make train-default's bags (urban_clear_100, urban_fog_101, ...)
PRETRAIN = [(s, w, 100 + 6 * r + 2 * i + j) for r in range(2) for i, s in enumerate(("urban", "loop", "rural"))
            for j, w in enumerate(("clear", "fog"))]
# held out: make train-default's validation bags plus two more (150 radar frames in all)
HELDOUT = [("urban", "clear", 200), ("loop", "clear", 201), ("rural", "clear", 202), ("urban", "fog", 203),
           ("loop", "fog", 204), ("rural", "fog", 205)]
# labelled: a few frames of each preset (75 radar frames): scarce, but every class's usual scenes

PROFILES = {
    "full": {
        "pretrain": PRETRAIN, "labelled": [("urban", "clear", 300), ("loop", "clear", 301), ("rural", "clear", 302)],
        "heldout": HELDOUT, "frames": {"pretrain": 80, "labelled": 20, "heldout": 20}, "sim": {},
        "labels": NEAR_FIELD + ["queries.num_queries=4096"],
        "pretrain_overrides": ["batch_size=8", "max_steps=2000", "epochs=1000", "optim.lr=1e-3",
                               "schedule.name=cosine", "schedule.warmup_steps=50", "schedule.min_lr_ratio=0.05"],
        "finetune_overrides": ["batch_size=4", "max_steps=200", "epochs=1000", "optim.lr=1e-3",
                               "objective_options.freeze_backbone=false"],
        # the head with and without the BatchNorm on its input features (docs/readme/downstream.md)
        "variants": {"plain": ["objective_options.head.feature_norm=false"],
                     "feature_norm": ["objective_options.head.feature_norm=true"]},
        "tasks": ["bev_seg", "occ_pred"], "seeds": [0, 1, 2, 3, 4], "curve_every": 2,
    },
    "ci": {
        "pretrain": [("urban", "clear", 1), ("loop", "clear", 2)], "labelled": [("urban", "clear", 1)],
        "heldout": [("rural", "clear", 3)], "frames": {"pretrain": 3, "labelled": 3, "heldout": 2},
        "sim": {"lidar": {"beams": 32, "azimuth_steps": 256}},
        "labels": ["grid.x_range=[0,12.8]", "grid.y_range=[-6.4,6.4]", "grid.z_range=[-3,3]", "grid.voxel_size=0.4",
                   "queries.num_queries=512"],
        "model": ["model.point_channels=[8]", "model.pool_groups=[2,2,2]", "model.plane_channels=8",
                  "model.backbone_channels=[8,16]", "model.tpv_channels=8", "model.occ_hidden=[16]"],
        "pretrain_overrides": ["batch_size=2", "max_steps=3", "epochs=1000"],
        "finetune_overrides": ["batch_size=2", "max_steps=2", "epochs=1000", "objective_options.freeze_backbone=false",
                               "objective_options.head.unet_channels=[8,16]"],
        "variants": {"plain": ["objective_options.head.feature_norm=false"]},
        "tasks": ["bev_seg", "occ_pred"], "seeds": [0, 1], "curve_every": 1,
    },
}
INITS = ("pretrained", "scratch")


def log(msg: str) -> None:
    print(f"transfer: {msg}", file=sys.stderr, flush=True)


# every training run: 1 thread (``--jobs`` of them share the cores), no workers
FIXED = ["threads=1", "num_workers=0", "device=cpu", "progress=false"]


def train_run(config: str, name: str, work: Path, overrides: list[str], budget: int) -> Path:
    """``WORK/runs/<name>-<config hash>`` trained to ``budget`` steps by ``rolls train`` in a
    subprocess with one thread; reused when it got there, resumed when it has fewer steps."""
    from rolls_core.experiments import run_dir_for, train_or_resume

    ov = [*overrides, *FIXED]
    return train_or_resume(REPO / config, run_dir_for(work, name, REPO / config, ov), ov, budget,
                           subprocess_threads=1, log=log)


def score_run(run: Path, heldout: Path, every: int) -> dict:
    """Held-out figures of ``run``'s epoch checkpoints (every ``every``-th and the last): a list of
    ``{"step", "miou", "vehicle_iou", ...}`` sorted by step; cached in ``run/transfer_scores.json``."""
    import torch

    from rolls_core import checkpoint
    from rolls_core.data.dataset import RollsDataset, collate
    from rolls_core.eval.downstream import evaluate_downstream

    cache_file = run / "transfer_scores.json"
    stamp = (run / "last.pt").stat().st_mtime_ns
    if cache_file.exists():
        cached = json.loads(cache_file.read_text())
        if cached.get("last_mtime_ns") == stamp and cached.get("every") == every:
            return cached["points"]
    torch.set_num_threads(1)
    ds = RollsDataset(heldout)
    epochs = sorted(run.glob("epoch_*.pt"))
    picks = [p for i, p in enumerate(epochs, 1) if i % every == 0] + [run / "last.pt"]
    points, seen = [], set()
    for ck_path in picks:
        ck = checkpoint.load(ck_path)
        step = int(ck.training.get("step", 0))
        if step in seen:
            continue
        seen.add(step)
        batches = (collate([ds[j] for j in range(i, min(i + 4, len(ds)))]) for i in range(0, len(ds), 4))
        res = evaluate_downstream(ck.build_model(), batches)
        (task, s), = res.items()
        points.append({"step": step, **{k: v for k, v in s.items() if k != "confusion"}})
    points.sort(key=lambda p: p["step"])
    from rolls_core.atomic import atomic_file

    with atomic_file(cache_file, "w") as f:
        f.write(json.dumps({"last_mtime_ns": stamp, "every": every, "points": points}, indent=1))
    return points


def summarize(scores: dict, tasks, seeds) -> tuple[list[str], dict]:
    """Markdown lines and the acceptance figures: per task, mean / std of the last checkpoint's
    mIoU and vehicle IoU over seeds for each init, and how many seeds the pre-trained run wins."""
    def stats(xs):
        return (statistics.fmean(xs), statistics.stdev(xs) if len(xs) > 1 else 0.0) if xs else (float("nan"), 0.0)

    lines = ["| task | init | mIoU per seed | mean +- std | vehicle IoU per seed | mean |",
             "|---|---|---|---|---|---|"]
    verdict = {}
    for task in tasks:
        final = {init: [scores[task][init][s][-1] for s in seeds] for init in INITS}
        for init in INITS:
            m = [p["miou"] for p in final[init]]
            v = [p["vehicle_iou"] for p in final[init]]
            mu, sd = stats(m)
            lines.append(f"| `{task}` | {init} | {' / '.join(f'{x:.3f}' for x in m)} | {mu:.3f} +- {sd:.3f} | "
                         f"{' / '.join(f'{x:.3f}' for x in v)} | {stats(v)[0]:.3f} |")
        pre = [p["miou"] for p in final["pretrained"]]
        scr = [p["miou"] for p in final["scratch"]]
        wins = sum(a > b for a, b in zip(pre, scr))
        # the learning curve: mean mIoU over seeds at each scored budget both inits reached
        curve = {}
        for init in INITS:
            runs = [scores[task][init][s] for s in seeds]
            n = min(len(r) for r in runs)
            curve[init] = [(runs[0][i]["step"], statistics.fmean(r[i]["miou"] for r in runs)) for i in range(n)]
        n = min(len(curve["pretrained"]), len(curve["scratch"]))
        ahead = sum(curve["pretrained"][i][1] > curve["scratch"][i][1] for i in range(n))
        verdict[task] = {"pretrained_mean": stats(pre)[0], "scratch_mean": stats(scr)[0],
                         "difference": stats(pre)[0] - stats(scr)[0], "seed_wins": wins, "seeds": len(seeds),
                         # PASS: higher on the mean AND ahead in most seeds (paired by seed), at the budget
                         "passed": stats(pre)[0] > stats(scr)[0] and 2 * wins > len(seeds),
                         "curve": curve, "budgets_ahead": ahead, "budgets": n,
                         "pretrained_vehicle": stats([p["vehicle_iou"] for p in final["pretrained"]])[0],
                         "scratch_vehicle": stats([p["vehicle_iou"] for p in final["scratch"]])[0],
                         "steps": final["pretrained"][0]["step"]}
    return lines, verdict


def curves_figure(scores: dict, tasks, seeds, path: Path) -> None:
    """Held-out mIoU against fine-tuning steps: one row per head variant, one column per task;
    thin lines are seeds, thick lines their mean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    variants = list(scores)
    fig, axes = plt.subplots(len(variants), len(tasks), figsize=(5.2 * len(tasks), 3.6 * len(variants)),
                             squeeze=False)
    for row, variant in zip(axes, variants):
        for ax, task in zip(row, tasks):
            for init, colour in zip(INITS, ("tab:blue", "tab:orange")):
                runs = [scores[variant][task][init][s] for s in seeds]
                n = min(len(r) for r in runs)
                steps = np.array([r["step"] for r in runs[0][:n]])
                m = np.array([[p["miou"] for p in r[:n]] for r in runs])
                for line in m:
                    ax.plot(steps, line, color=colour, alpha=0.3, lw=1)
                ax.plot(steps, m.mean(0), color=colour, lw=2, marker="o", label=f"{init} (mean of {len(seeds)} seeds)")
            ax.set_title(f"{task}, head `{variant}`: held-out mIoU")
            ax.set_xlabel("fine-tuning steps")
            ax.set_ylabel("mIoU (classes 1-6)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    fig.tight_layout()
    from rolls_core.atomic import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ci", action="store_true", help="the reduced pipeline (tests the plumbing)")
    p.add_argument("--work", default=None, help="caches and runs (default runs/transfer/<profile>, git-ignored)")
    p.add_argument("--bags", default=None, help="simulated bags, reused by name (default runs/default/bags; "
                                                "--ci: WORK/bags)")
    p.add_argument("--out", default=None, help="report folder (default WORK/report)")
    p.add_argument("--jobs", type=int, default=2, help="training runs at a time, 1 thread each (default 2)")
    p.add_argument("--pretrained", default=None, help="use this stage-1/2 checkpoint (same grid and model "
                                                      "sizes) instead of pre-training one")
    args = p.parse_args(argv)
    name = "ci" if args.ci else "full"
    prof = PROFILES[name]
    work = Path(args.work or REPO / "runs" / "transfer" / name)
    bags_dir = Path(args.bags or (work / "bags" if args.ci else REPO / "runs" / "default" / "bags"))
    out = Path(args.out or work / "report")
    (work / "runs").mkdir(parents=True, exist_ok=True)
    from rolls_core.experiments import ensure_bag, ensure_cache

    times = {}
    t = time.perf_counter()
    sets = {k: [ensure_bag(s, bags_dir, prof["frames"][k], prof["sim"], log=log) for s in prof[k]]
            for k in ("pretrain", "labelled", "heldout")}
    times["simulate_s"] = time.perf_counter() - t
    t = time.perf_counter()
    caches = {k: ensure_cache(v, work / "cache" / k, prof["labels"]) for k, v in sets.items()}
    times["labels_s"] = time.perf_counter() - t
    model = prof.get("model", [])

    t = time.perf_counter()
    if args.pretrained:
        pretrained = Path(args.pretrained)
    else:
        budget = int(next(o for o in prof["pretrain_overrides"] if o.startswith("max_steps=")).split("=")[1])
        ov = [f"data.cache=[{caches['pretrain']}]", f"data.val_cache=[{caches['heldout']}]",
              *prof["pretrain_overrides"], *model]
        pretrained = train_run("params/train_stage1.yaml", "stage1", work, ov, budget) / "last.pt"
    times["pretrain_s"] = time.perf_counter() - t

    t = time.perf_counter()
    budget = int(next(o for o in prof["finetune_overrides"] if o.startswith("max_steps=")).split("=")[1])
    variants = prof["variants"]
    jobs = []
    for variant, extra in variants.items():
        for task in prof["tasks"]:
            for seed in prof["seeds"]:
                for init in INITS:
                    ov = [f"data.cache=[{caches['labelled']}]", "data.val_fraction=0.0", f"seed={seed}",
                          f"init_from={pretrained if init == 'pretrained' else 'null'}", *prof["finetune_overrides"],
                          *extra, *model]
                    jobs.append((f"params/train_{task}.yaml", f"{task}_{init}_s{seed}", ov,
                                 (variant, task, init, seed)))
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        runs = list(pool.map(lambda j: train_run(j[0], j[1], work, j[2], budget), jobs))
    times["finetune_s"] = time.perf_counter() - t

    t = time.perf_counter()
    scores: dict = {v: {task: {init: {} for init in INITS} for task in prof["tasks"]} for v in variants}
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        pts = list(pool.map(lambda r: score_run(r, caches["heldout"], prof["curve_every"]), runs))
    for (*_, (variant, task, init, seed)), points in zip(jobs, pts):
        scores[variant][task][init][seed] = points
    times["score_s"] = time.perf_counter() - t

    from rolls_core.data.dataset import RollsDataset

    n = {k: len(RollsDataset(v)) for k, v in caches.items()}
    lines = [f"# Pre-trained vs scratch on the downstream tasks ({name} profile)", "",
             f"Pre-training: stage 1 on {n['pretrain']} frames ({len(sets['pretrain'])} sequences), "
             f"LiDAR pseudo labels only; checkpoint `{pretrained}`.",
             f"Fine-tuning: {n['labelled']} labelled frames ({', '.join(b.name for b in sets['labelled'])}), "
             f"{budget} steps, `{' '.join(prof['finetune_overrides'])}`, seeds {prof['seeds']}; the same config, "
             "data, seed and budget for both inits.",
             f"Scored on {n['heldout']} held-out frames ({', '.join(b.name for b in sets['heldout'])}); "
             "mIoU over classes 1-6 of the last checkpoint. PASS: a higher mean over seeds and ahead in most "
             "seeds (paired by seed)."]
    verdicts = {}
    for variant, extra in variants.items():
        table, verdict = summarize(scores[variant], prof["tasks"], prof["seeds"])
        verdicts[variant] = verdict
        lines += ["", f"## Head variant `{variant}` (`{' '.join(extra) or 'the config as it is'}`)", "", *table, ""]
        for task, v in verdict.items():
            lines.append(f"- **{'PASS' if v['passed'] else 'FAIL'}** `{task}`: pre-trained mean mIoU "
                         f"{v['pretrained_mean']:.3f} vs scratch {v['scratch_mean']:.3f} ({v['difference']:+.3f}); "
                         f"pre-trained ahead in {v['seed_wins']} of {v['seeds']} seeds; vehicle IoU "
                         f"{v['pretrained_vehicle']:.3f} vs {v['scratch_vehicle']:.3f}; mean curve ahead at "
                         f"{v['budgets_ahead']} of {v['budgets']} budgets (step: pre-trained/scratch "
                         + ", ".join(f"{a[0]}: {a[1]:.3f}/{b[1]:.3f}" for a, b in
                                     zip(v["curve"]["pretrained"], v["curve"]["scratch"])) + ")")
    times["total_s"] = sum(times.values())
    lines += ["", "Learning curves: `transfer_curves.png`. Wall time (s): "
              + ", ".join(f"{k} {v:.0f}" for k, v in times.items()) + f"; load average {os.getloadavg()[0]:.1f}."]
    out.mkdir(parents=True, exist_ok=True)
    from rolls_core.eval.report import write_atomic

    write_atomic(out / "transfer.md", "\n".join(lines) + "\n")
    write_atomic(out / "transfer.json", json.dumps({"profile": name, "verdict": verdicts, "scores": scores,
                                                    "frames": n, "times": times, "pretrained": str(pretrained),
                                                    "runs": {str(r): list(j[3]) for j, r in zip(jobs, runs)}},
                                                   indent=1) + "\n")
    curves_figure(scores, prof["tasks"], prof["seeds"], out / "transfer_curves.png")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
