#!/usr/bin/env python3
"""Ablation of stage 1's supervision: ``make ablation``.

Four stage-1 runs that differ only in what supervises them, at one step budget, from one seed,
on one cache, scored on held-out bags beside the rows that need no learning:

| run | ``loss.supervision`` | ``data.resample_queries`` |
|---|---|---|
| ``paper_fixed`` | ``paper`` (the paper's queries and height maps) | false (drawn once by ``rolls labels``: the paper) |
| ``paper_resampled`` | ``paper`` | true (fresh queries at every visit) |
| ``rays_fixed`` | ``rays`` (plus the dense ray term) | false |
| ``rays_resampled`` | ``rays`` | true (``params/train_stage1_rays.yaml``) |

Everything else is ``params/train_stage1_rays.yaml`` (network, optimiser, augmentation), with a
cosine schedule sized to the budget. ``rolls eval`` scores the four checkpoints on ``--bags``
(single scans, ``--max-frames`` per bag) into ``--out`` (``metrics.json``, ``report.md``) and
``--out``/summary.md gets one table. Runs and reports are reused when they exist.

    .venv/bin/python scripts/ablation_supervision.py --cache CACHE --bags DIR [--steps 300] [key.path=value ...]
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RUNS = {"paper_fixed": ("paper", False), "paper_resampled": ("paper", True),
        "rays_fixed": ("rays", False), "rays_resampled": ("rays", True)}
COLUMNS = ("obs_iou", "obs_free_called_occupied", "ece", "bev_obstacle_f1", "bev_free_recall",
           "bev_obstacle_called_free", "height_mae", "CD")
REFERENCES = ("ground_prior", "raw_radar_smear")


def log(msg: str) -> None:
    print(f"ablation: {msg}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", type=Path, nargs="+", required=True, help="training cache(s) (rolls labels)")
    ap.add_argument("--bags", type=Path, required=True, help="folder of held-out bags (every subfolder is one)")
    ap.add_argument("--bag-glob", default="*", help="which subfolders of --bags (default all)")
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "ablation")
    ap.add_argument("--out", type=Path, default=None, help="report folder (default WORK/report)")
    ap.add_argument("--steps", type=int, default=300, help="optimizer steps per run")
    ap.add_argument("--max-frames", type=int, default=3, help="scans scored per held-out bag")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("overrides", nargs="*", help="more rolls train overrides for every run (e.g. batch_size=8)")
    args = ap.parse_args(argv)
    from rolls_core.eval.cli import evaluate
    from rolls_core.experiments import steps_done, train_or_resume

    frames = sum(json.loads((Path(c) / "manifest.json").read_text())["frames"] for c in args.cache)
    batch = next((int(o.split("=", 1)[1]) for o in args.overrides if o.startswith("batch_size=")), 16)
    epochs = max(1, math.ceil(args.steps / max(1, frames // batch)))  # the cosine spans epochs x frames / batch
    caches = [Path(c).resolve() for c in args.cache]  # one spelling of the path: a rerun resumes the same config
    data = [f"data.cache=[{','.join(map(str, caches))}]", "data.val_cache=[]", "data.val_fraction=0.05"]
    ckpts = {}
    for name, (supervision, resample) in RUNS.items():
        run = train_or_resume(ROOT / "params" / "train_stage1_rays.yaml", args.work / name,
                              [*data, f"loss.supervision={supervision}", f"data.resample_queries={str(resample).lower()}",
                               f"epochs={epochs}", f"max_steps={args.steps}", "schedule.name=cosine",
                               "schedule.warmup_steps=20", "schedule.min_lr_ratio=0.05", f"threads={args.threads}",
                               "num_workers=1", "progress=false", *args.overrides], log=log)
        ckpts[name] = run / "last.pt"
    out = args.out or args.work / "report"
    bags = sorted(p for p in args.bags.glob(args.bag_glob) if p.is_dir())
    if not (out / "metrics.json").exists():
        evaluate([f"{k}={v}" for k, v in ckpts.items()], bags, out, max_frames=args.max_frames, figures=False,
                 progress=False, scans=1)
    m = json.loads((out / "metrics.json").read_text())["mean"]
    rows = [*RUNS, *(f"{k}_no_input" for k in RUNS), *REFERENCES]
    steps = sorted({steps_done(c.parent) for c in ckpts.values()})
    lines = [f"Stage 1 at {'/'.join(map(str, steps))} steps each (batch {batch}) on {frames} frames ({', '.join(map(str, args.cache))}); "
             f"{len(bags)} held-out bags, {args.max_frames} scans each, single scans.", "",
             "| row | " + " | ".join(COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    for r in rows:
        if r in m:
            vals = [m[r].get(c) for c in COLUMNS]
            lines.append(f"| `{r}` | " + " | ".join("-" if v is None or v != v else f"{v:.3f}" for v in vals) + " |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
