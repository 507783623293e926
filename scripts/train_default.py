"""Train the bundled default model: ``make train-default``.

1. simulate the training bags, skipping bags that already exist: every world scenario
   (urban, loop, rural, suburb, parking, industrial, open, mixed) with every simulated radar
   preset (default, conti_ars548, zf_frgen21, ti_iwr6843, oculii_eagle: 40 bags, each pair
   once), clear, fog and smoke, the radar's mounting height varying from bag to bag (0.4 to
   1.5 m, :data:`RADAR_HEIGHTS`); and validation bags of other seeds (:data:`VAL_BAGS`);
2. ``rolls labels`` them into one cache per radar preset (each decoded through its sensor
   preset). The labels come from the simulator's clean LiDAR scan (``/lidar/points_clean``):
   on your own bags the LiDAR you recorded supervises;
3. ``rolls train --config params/train_stage1_rays.yaml`` (stage 1 plus the dense ray term,
   queries redrawn every visit) with the radar randomised in density (5-100 % of the points),
   power (+-6 dB) and elevation noise (up to 3 deg); the navigation metrics on the validation
   bags score the epochs (:data:`SELECT_EPOCHS`, reported in ``selection.json``);
4. ``params/train_stage1_temporal.yaml``: 600 steps on the last K = 1..5 scans with each point's
   age (30 % of the items without odometry: the Doppler ego-motion). ``--mount-twins`` adds
   the training bags' mounting twins (:data:`MOUNT_TWINS`: the same world, drive and radar with
   the radar at another height) to this step and the next (runs ``*_twins``): measured, it
   changed neither the mounting agreement nor the held-out metrics (docs/readme/training.md), so
   the bundled model is trained without them;
5. the BEV segmentation head on the frozen network (``params/train_bev_seg.yaml``);
6. score on the validation frames against the simulator's true occupancy and write
   ``rolls_core/weights/default.pt`` (weights only) and its model card ``default.md``. No fitted
   calibration (``docs/readme/calibration.md``: it cut the grid's obstacle F1 at Nav2's 65).

Everything lands under ``--work`` (default ``runs/default``); re-running reuses finished steps.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SCENARIOS = ("urban", "loop", "rural", "suburb", "parking", "industrial", "open", "mixed")
RADARS = ("default", "conti_ars548", "zf_frgen21", "ti_iwr6843", "oculii_eagle")
WEATHERS = ("clear", "fog", "clear", "smoke")
# radar mounting height (m above the ground), cycled over the bags
RADAR_HEIGHTS = (0.4, 1.5, 0.7, 1.2, 0.55, 1.0)
# bag i: scenario i % 8 with radar i % 5 (all 40 pairs once), weather (i // 10) % 4, seed 1000 + i
TRAIN_BAGS = [(SCENARIOS[i % 8], WEATHERS[(i // 10) % 4], 1000 + i, RADARS[i % 5], RADAR_HEIGHTS[i % 6])
              for i in range(40)]
# mounting twins: each training bag of these presets again, same world, drive and radar, with the
# radar at the height three places further in RADAR_HEIGHTS (0.4 <-> 1.2, 1.5 <-> 0.55, 0.7 <-> 1.0)
TWIN_RADARS = ("default", "zf_frgen21", "ti_iwr6843")
MOUNT_TWINS = [(s, w, seed, radar, RADAR_HEIGHTS[(RADAR_HEIGHTS.index(h) + 3) % len(RADAR_HEIGHTS)])
               for s, w, seed, radar, h in TRAIN_BAGS if radar in TWIN_RADARS]
# validation: one bag per scenario, other seeds, radars cycled, the simulator's rig (0.7 m)
VAL_BAGS = [(SCENARIOS[i], ("clear", "fog")[i % 2], 200 + i, RADARS[i % 5], 0.7) for i in range(8)]
LIDAR_TOPIC = "/lidar/points_clean"
TRAIN_OVERRIDES = ["threads=2", "num_workers=1", "epochs=10", "schedule.name=cosine", "schedule.warmup_steps=50",
                   "schedule.min_lr_ratio=0.05", "data.augment.keep_min=0.05", "data.augment.power_offset_db=6",
                   "data.augment.elevation_noise_deg=3"]
SELECT_EPOCHS = (4, 6, 8, 10)
MAX_FREE_CALLED_OCCUPIED = 0.15


def sh(*cmd: str) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def log(msg: str) -> None:
    print(f"train-default: {msg}", file=sys.stderr, flush=True)


def select_epoch(run: Path, val_groups: dict[str, list[Path]], out: Path, max_frames: int) -> Path:
    """The epoch checkpoint of ``run`` (:data:`SELECT_EPOCHS`) with the best validation
    ``obs_iou`` among those calling at most :data:`MAX_FREE_CALLED_OCCUPIED` of the observed free
    space occupied (all candidates when none does), pooled frame-weighted over the sensor groups."""
    cands = {f"e{e}": run / f"epoch_{e:03d}.pt" for e in SELECT_EPOCHS if (run / f"epoch_{e:03d}.pt").exists()}
    if not cands:
        return run / "last.pt"
    score: dict[str, dict[str, float]] = {k: {"obs_iou": 0.0, "obs_free_called_occupied": 0.0, "n": 0} for k in cands}
    for sensor, bags in val_groups.items():
        rep = out / f"select_{sensor}"
        if not (rep / "metrics.json").exists():
            sh(sys.executable, "-m", "rolls_core.cli", "eval", *[a for k, c in cands.items() for a in ("--checkpoint", f"{k}={c}")],
               *[a for b in bags for a in ("--bag", str(b))], "--out", str(rep), "--sensor", sensor,
               "--max-frames", str(max_frames), "--threads", "2", "--no-figures", "--quiet", "--methods", *cands)
        m = json.loads((rep / "metrics.json").read_text())
        n = sum(m["frames"].values())
        for k in cands:
            for key in ("obs_iou", "obs_free_called_occupied"):
                score[k][key] += n * m["mean"][k][key]
            score[k]["n"] += n
    table = {k: {key: v[key] / max(v["n"], 1) for key in ("obs_iou", "obs_free_called_occupied")} for k, v in score.items()}
    log("epoch selection on the validation bags: " + json.dumps(table))
    ok = [k for k, v in table.items() if v["obs_free_called_occupied"] <= MAX_FREE_CALLED_OCCUPIED] or list(table)
    best = max(ok, key=lambda k: table[k]["obs_iou"])
    with open(out / "selection.json", "w") as f:
        json.dump({"table": table, "chosen": best}, f, indent=1)
    return cands[best]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "default")
    ap.add_argument("--frames", type=int, default=64, help="LiDAR frames per training bag")
    ap.add_argument("--val-frames", type=int, default=16, help="LiDAR frames per validation bag")
    ap.add_argument("--select-frames", type=int, default=4, help="validation scans per bag in the epoch selection")
    ap.add_argument("--config", type=Path, default=ROOT / "params" / "train_stage1_rays.yaml")
    ap.add_argument("--weights", type=Path, default=ROOT / "rolls_core" / "weights" / "default.pt")
    ap.add_argument("--cache-dir", type=Path, default=None, help="the label caches (default WORK/cache)")
    ap.add_argument("--reuse-stage1", action="store_true",
                    help="take WORK/stage1_rays as it is, without the resume check (e.g. after the caches moved)")
    ap.add_argument("--mount-twins", action="store_true",
                    help="the several-scan fine-tune and the BEV head also on the mounting twins (MOUNT_TWINS)")
    ap.add_argument("--fusion", choices=("sum", "gated"), default="sum",
                    help="the occupancy head's plane fusion (model.fusion) in every step (docs/readme/model.md)")
    ap.add_argument("overrides", nargs="*", help="rolls train overrides, e.g. epochs=1")
    args = ap.parse_args()
    from rolls_core.experiments import ensure_bag, ensure_cache, steps_done, train_or_resume
    from rolls_core.sensors import bag_sensor

    work: Path = args.work
    t0 = time.time()

    def bags(spec, frames):
        return [ensure_bag((s, w, seed), work / "bags", frames, hashed=True, workers=2, log=log,
                           sim={"radar_preset": radar, "radar_extrinsic": {"xyz": [3.6, 0.15, h], "rpy_deg": [-0.3, -1.5, 0.8]}})
                for s, w, seed, radar, h in spec]

    def by_sensor(group):
        out: dict[str, list[Path]] = {}
        for b in group:
            out.setdefault(bag_sensor(b) or "sim", []).append(b)
        return out

    train_groups, val_groups = by_sensor(bags(TRAIN_BAGS, args.frames)), by_sensor(bags(VAL_BAGS, args.val_frames))
    twin_groups = by_sensor(bags(MOUNT_TWINS, args.frames)) if args.mount_twins else {}
    labels = [f"data.lidar_topic={LIDAR_TOPIC}"]
    cache_dir = args.cache_dir or work / "cache"
    caches = [ensure_cache(g, cache_dir / f"train_{sensor}", [*labels, f"data.sensor={sensor}"], strict=True)
              for sensor, g in sorted(train_groups.items())]
    val = [ensure_cache(g, cache_dir / f"val_{sensor}", [*labels, f"data.sensor={sensor}"], strict=True)
           for sensor, g in sorted(val_groups.items())]
    twins = [ensure_cache(g, cache_dir / f"twins_{sensor}", [*labels, f"data.sensor={sensor}"], strict=True)
             for sensor, g in sorted(twin_groups.items())]
    t_data = time.time() - t0
    data = [f"data.cache=[{','.join(map(str, caches))}]", f"data.val_cache=[{','.join(map(str, val))}]"]
    fusion = f"model.fusion={args.fusion}"  # every step: init_from copies the gate only into a gated model
    if args.reuse_stage1 and steps_done(work / "stage1_rays") > 0:
        run = work / "stage1_rays"
        log(f"reusing {run} as it is ({steps_done(run)} steps)")
    else:
        run = train_or_resume(args.config, work / "stage1_rays", [*data, *TRAIN_OVERRIDES, fusion, *args.overrides],
                              log=log)
    # the validation navigation metrics flattened after epoch 6 (obs_iou 0.404 / 0.407 / 0.407 at
    # epochs 6 / 8 / 10): the selection is reported, and the last epoch goes on
    chosen = select_epoch(run, val_groups, work / "stage1_rays", args.select_frames)
    log(f"best validation epoch: {chosen.name}; continuing from {run / 'last.pt'}")
    # several scans: K in 1..5 per item, the age of each point, 30% of the items without odometry
    # (with --mount-twins also on the twins: 5,312 scans, a 2-epoch schedule stopped at 600 steps)
    tune = [f"data.cache=[{','.join(map(str, caches + twins))}]", data[1]] if twins else data
    suffix = "_twins" if twins else ""
    temporal = train_or_resume(ROOT / "params" / "train_stage1_temporal.yaml", work / f"stage1_temporal{suffix}",
                               [f"init_from={run / 'last.pt'}", *tune, f"epochs={2 if twins else 3}",
                                "threads=2", "num_workers=1", fusion], log=log)
    # the BEV segmentation head on the frozen network (its occupancy stays bit-identical)
    seg = train_or_resume(ROOT / "params" / "train_bev_seg.yaml", work / f"bev_seg{suffix or '_temporal'}",
                          [f"init_from={temporal / 'last.pt'}", *tune, "model.age_feature=true", "data.temporal.k_max=5",
                           "data.temporal.odom_dropout=0.3", "threads=2", "num_workers=1", "max_steps=1200", fusion],
                          log=log)
    t_train = time.time() - t0 - t_data
    # docs/readme/calibration.md: a fitted calibration cut the grid's obstacle F1 at Nav2's 65, so
    # the bundled model ships without one (the ray term keeps ECE within 0.1)
    sh(sys.executable, str(ROOT / "scripts" / "score_default.py"), "--checkpoint", str(seg / "last.pt"),
       "--val-cache", str(val[0]), "--out", str(args.weights),
       "--timing", json.dumps({"data_s": round(t_data), "train_s": round(t_train), "best_epoch": chosen.name}))
    print(f"default model written to {args.weights} in {(time.time() - t0) / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
