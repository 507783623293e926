"""Score a model the way a robot uses it, on held-out simulated worlds: ``make eval-default``.

1. simulate the held-out bags when missing (:data:`HELDOUT`: seeds never trained on, every world
   scenario, clear, fog and smoke, and the sparse and medium radar presets; the simulator's rig);
2. ``rolls eval`` per radar sensor (each group decoded through its preset), the navigation metrics
   beside the rows that need no learning (``all_occupied``, ``ground_prior``, ``raw_radar``,
   ``raw_radar_smear``, the model with no input) and the acceptance verdict; the default radar's
   group also at 5 % and 25 % of the points (``--radar-keep``);
3. ``summary.md`` / ``summary.json`` in ``--out``: one table per group and density.

Re-running reuses the bags and every finished group report (delete a group folder to redo it).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rolls_core.eval.cli import TRUTH_GROUNDS  # noqa: E402 - the repository on the path first
from rolls_core.frames import GROUND_ESTIMATES, OCCLUSIONS  # noqa: E402
# (scenario, weather, seed, radar preset); seeds 300-303 are the earlier held-out table's worlds
HELDOUT = [("urban", "clear", 300, "default"), ("loop", "clear", 301, "default"), ("rural", "clear", 302, "default"),
           ("urban", "fog", 303, "default"), ("suburb", "clear", 304, "default"), ("parking", "clear", 305, "default"),
           ("industrial", "smoke", 306, "default"), ("open", "clear", 307, "default"), ("mixed", "fog", 308, "default"),
           ("urban", "clear", 310, "ti_iwr6843"), ("suburb", "clear", 311, "ti_iwr6843"),
           ("parking", "fog", 312, "ti_iwr6843"), ("urban", "clear", 320, "zf_frgen21"),
           ("mixed", "clear", 321, "zf_frgen21"), ("industrial", "clear", 322, "zf_frgen21")]
MOTION_KEYS = ("scans", "dynamic_precision", "dynamic_recall", "ego_velocity_error_median", "dynamic_truth")
COLUMNS = ("obs_iou", "obs_band_iou", "obs_free_called_occupied", "ece", "bev_obstacle_f1", "bev_obstacle_f1_near",
           "bev_free_recall", "bev_obstacle_called_free", "bev_obstacle_called_free_in_sight", "height_mae")


def motion_line(motion: dict) -> str:
    """One line of a group's moving detections and Doppler ego-velocity (``rolls eval``'s metrics.json keys)."""
    def f(v):
        return "-" if v is None or v != v else f"{v:.3f}"
    truth = motion.get("dynamic_truth") or {}
    note = "" if not truth.get("odometry") else (
        f"; {truth['odometry']} scans scored against the odometry-compensated Doppler (bags without "
        "/eval/radar_motion: simulate them again to score against the objects)")
    return (f"Moving detections (K = {motion.get('scans')}, Doppler ego-velocity): precision "
            f"{f(motion.get('dynamic_precision'))}, recall {f(motion.get('dynamic_recall'))}, ego-velocity error "
            f"median {f(motion.get('ego_velocity_error_median'))} m/s{note}.")


def log(msg: str) -> None:
    print(f"eval-default: {msg}", file=sys.stderr, flush=True)


def table(mean: dict, rows: list[str]) -> list[str]:
    out = ["| row | " + " | ".join(COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    for r in rows:
        if r in mean:
            vals = [mean[r].get(c) for c in COLUMNS]
            out.append(f"| `{r}` | " + " | ".join("-" if v is None or v != v else f"{v:.3f}" for v in vals) + " |")
    return out


def sight_lines(row: dict) -> list[str]:
    """What the radar could see of the observed truth, and the model's free recall there."""
    def ok(v):
        return isinstance(v, float) and v == v

    obst, free, rec = (row.get(k) for k in ("bev_obstacle_in_sight", "bev_free_in_sight", "bev_free_recall_in_sight"))
    if not ok(obst):
        return []
    text = f"In the radar's line of sight: {obst:.0%} of the observed obstacle cells"
    if ok(free):
        text += f", {free:.0%} of the observed free cells" + (f" ({rec:.0%} of those published free)" if ok(rec) else "")
    return [text + " (`_in_sight`: scored over those only).", ""]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=str(ROOT / "rolls_core" / "weights" / "default.pt"), help="[NAME=]CKPT")
    ap.add_argument("--bags", type=Path, default=ROOT / "runs" / "heldout3", help="held-out bag folder")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "heldout3_report")
    ap.add_argument("--frames", type=int, default=20, help="LiDAR frames per held-out bag")
    ap.add_argument("--max-frames", type=int, default=8, help="radar scans scored per bag")
    ap.add_argument("--radar-keep", default="0.05,0.25,1", help="densities of the default radar's group")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--truth-ground", choices=TRUTH_GROUNDS, default="terrain",
                    help="rolls eval --truth-ground: the truth's band over each frame's terrain (default) or the "
                         "z = 0 plane")
    ap.add_argument("--ground-estimate", choices=GROUND_ESTIMATES, default=None,
                    help="rolls eval --ground-estimate: what every row's obstacle band stands on (default: the model's)")
    ap.add_argument("--occlusion", choices=OCCLUSIONS, default=None,
                    help="rolls eval --occlusion: a would-be free cell behind a published obstacle is unknown, or "
                         "keeps its value (off) (default: the model's)")
    args = ap.parse_args()
    from rolls_core.experiments import ensure_bag
    from rolls_core.sensors import bag_sensor

    name, _, ckpt = args.checkpoint.rpartition("=")
    name = name or "default"
    groups: dict[str, list[Path]] = {}
    for scenario, weather, seed, radar in HELDOUT:
        bag = ensure_bag((scenario, weather, seed), args.bags, args.frames, {"radar_preset": radar},
                         prefix="" if radar == "default" else f"{radar}_", workers=2, log=log)
        groups.setdefault(bag_sensor(bag) or "sim", []).append(bag)
    args.out.mkdir(parents=True, exist_ok=True)
    summary: dict = {"checkpoint": ckpt, "groups": {}}
    lines = [f"# Held-out navigation metrics of `{ckpt}`", "",
             f"`python scripts/eval_default.py --checkpoint {args.checkpoint}` ({args.max_frames} scans per bag; "
             f"BEV truth over the {'terrain' if args.truth_ground == 'terrain' else 'z = 0 plane'}"
             + (f"; the band on `--ground-estimate {args.ground_estimate}`" if args.ground_estimate else "")
             + (f"; `--occlusion {args.occlusion}`" if args.occlusion else "") + ").", ""]
    rows = [name, f"{name}_no_input", "all_occupied", "ground_prior", "raw_radar", "raw_radar_smear"]
    for sensor, bags in groups.items():
        rep = args.out / sensor
        keep = args.radar_keep if sensor == "sim" else "1"
        if not (rep / "metrics.json").exists():
            cmd = [sys.executable, "-m", "rolls_core.cli", "eval", "--checkpoint", f"{name}={ckpt}",
                   *[a for b in bags for a in ("--bag", str(b))], "--out", str(rep), "--sensor", sensor,
                   "--max-frames", str(args.max_frames), "--threads", str(args.threads), "--radar-keep", keep,
                   "--truth-ground", args.truth_ground,  # a TI preset fits its Doppler in the plane by itself
                   *(["--ground-estimate", args.ground_estimate] if args.ground_estimate else []),
                   *(["--occlusion", args.occlusion] if args.occlusion else [])]
            log(" ".join(cmd))
            subprocess.run(cmd, check=True)
        m = json.loads((rep / "metrics.json").read_text())
        if m.get("navigation", {}).get("truth_ground", "plane") != args.truth_ground:
            raise SystemExit(f"eval-default: {rep} was scored with --truth-ground "
                             f"{m.get('navigation', {}).get('truth_ground', 'plane')}, not {args.truth_ground}: "
                             "give another --out (or delete that folder)")
        for key, wanted in (("ground_estimate", args.ground_estimate), ("occlusion", args.occlusion)):
            scored_on = m.get("navigation", {}).get("obstacle", {}).get(key)
            if wanted and scored_on != wanted:
                raise SystemExit(f"eval-default: {rep} was scored with --{key.replace('_', '-')} {scored_on}, not "
                                 f"{wanted}: give another --out (or delete that folder)")
        by_keep = m.get("by_radar_keep") or {str(m.get("radar_keep", 1)): {"mean": m["mean"], "acceptance": m.get("acceptance", {})}}
        motion = {k: m.get(k) for k in MOTION_KEYS}
        summary["groups"][sensor] = {"bags": [b.name for b in bags], "frames": m["frames"], "motion": motion,
                                     "by_radar_keep": {
            k: {"mean": {r: {c: d["mean"][r].get(c) for c in COLUMNS} for r in rows if r in d["mean"]},
                "passed": d.get("acceptance", {}).get(name, {}).get("passed")} for k, d in by_keep.items()}}
        for k, d in by_keep.items():
            verdict = d.get("acceptance", {}).get(name, {})
            failed = [c for c, v in verdict.get("criteria", {}).items() if v.get("passed") is False]
            lines += [f"## {sensor} radar, {float(k):.0%} of the points ({', '.join(b.name for b in bags)})", "",
                      *table(d["mean"], rows), "", *sight_lines(d["mean"].get(name, {})),
                      "Acceptance: " + ("passed" if verdict.get("passed") else
                                        "failed: " + ", ".join(failed) if failed else "not measurable"), ""]
        lines += [motion_line(motion), ""]
    from rolls_core.eval.report import write_atomic

    summary["truth_ground"] = args.truth_ground
    summary["ground_estimate"] = args.ground_estimate
    summary["occlusion"] = args.occlusion
    write_atomic(args.out / "summary.json", json.dumps(summary, indent=1))
    write_atomic(args.out / "summary.md", "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
