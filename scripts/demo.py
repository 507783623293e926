#!/usr/bin/env python3
"""The main job end to end: simulated radar -> the real occupancy node over DDS -> figures.

    .venv/bin/python scripts/demo.py [--bag BAG] [--out demo_out] [--frames 30] [--checkpoint CKPT]

1. simulates a short urban bag in fog (or takes ``--bag``),
2. starts the real ``occupancy_node`` executable of the venv (a subprocess, the shipped
   ``params/occupancy_node.yaml``) in a private ROS domain,
3. plays the bag's ``/radar/points`` into it over DDS at the recorded rate and records the
   node's outputs into ``OUT/node_outputs`` (rosbag2, stamps = input stamps),
4. stops the node with SIGINT, and writes into ``OUT``: ``occupancy.png`` (the OccupancyGrid
   over the LiDAR ground truth), ``height.png`` (the height map), ``occupancy_3d.png`` (side
   view of the occupied voxels), ``bev_segmentation.png`` (when the model has that head) and ``latency.md`` / ``latency.json`` (the node's own
   /diagnostics: arrival -> publish p50/p99, drops, input rate).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bag", type=Path, help="input bag with /radar/points (default: simulate one)")
    p.add_argument("--out", type=Path, default=ROOT / "demo_out", help="output folder (default: demo_out)")
    p.add_argument("--frames", type=int, default=30, help="LiDAR frames to simulate (10 Hz; default 30)")
    p.add_argument("--weather", default="fog", choices=("clear", "fog", "smoke"), help="simulated weather")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--checkpoint", help="model checkpoint (default: the bundled default model)")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor")
    return p.parse_args(argv)


def log(msg: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def simulate(out: Path, frames: int, weather: str, seed: int) -> Path:
    from rolls_core.sim import SimConfig, simulate_bag

    bag = out / f"sim_urban_{weather}_{frames}"
    if bag.exists():
        log(f"reusing {bag}")
        return bag
    t0 = time.perf_counter()
    simulate_bag(SimConfig(scenario="urban", weather=weather, frames=frames, seed=seed), bag, progress=True)
    log(f"simulated {frames} frames into {bag} in {time.perf_counter() - t0:.1f} s")
    return bag


class NodeProcess:
    """The real ``occupancy_node`` executable, its output echoed with a prefix."""

    def __init__(self, domain: int, checkpoint: str | None):
        exe = Path(sys.executable).with_name("occupancy_node")
        cmd = [str(exe), "--ros-args", "--params-file", str(ROOT / "params" / "occupancy_node.yaml")]
        if checkpoint:
            cmd += ["-p", f"checkpoint:={checkpoint}"]
        env = {**os.environ, "ROS_DOMAIN_ID": str(domain), "PYTHONUNBUFFERED": "1"}
        log("starting: " + " ".join(cmd))
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        self.ready = threading.Event()
        self.lines: list[str] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)
            print("    node| " + line.rstrip(), flush=True)
            if "-> /rolls/occupancy in frame" in line:
                self.ready.set()

    def wait_ready(self, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while not self.ready.wait(0.2):
            if self.proc.poll() is not None:
                raise SystemExit(f"demo: occupancy_node exited with status {self.proc.returncode} at start")
            if time.monotonic() > deadline:
                raise SystemExit("demo: occupancy_node did not start in time")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.reader.join(5)
        return self.proc.returncode


def _messages(bag: Path, topic: str) -> list[tuple[int, object]]:
    from rolls_core.data.bags import topic_messages

    return topic_messages(bag, topic)


def _nearest(items: list[tuple[int, object]], stamp: int):
    stamps = np.array([s for s, _ in items])
    return items[int(np.argmin(np.abs(stamps - stamp)))][1]


def _save(fig, path: Path) -> Path:
    from rolls_core.atomic import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    return path


def figures(input_bag: Path, outputs: Path, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from msg_adapters import image_to_numpy, occupancy_grid_to_numpy, read_points

    grids = _messages(outputs, "/rolls/occupancy")
    if not grids:
        raise SystemExit(f"demo: the node published no OccupancyGrid into {outputs}")
    stamp, grid_msg = grids[len(grids) // 2]
    g = occupancy_grid_to_numpy(grid_msg)
    X, Y = g.grid.shape
    extent = (g.origin[0], g.origin[0] + X * g.resolution, g.origin[1], g.origin[1] + Y * g.resolution)
    paths = []

    # Seen from above: x forward = up, y left = left. grid[i, j] is (x, y), so the image is the
    # grid flipped on both axes (row 0 = x max, column 0 = y max).
    fig, ax = plt.subplots(figsize=(7, 7))
    shown = np.where(g.grid < 0, np.nan, g.grid.astype(float))
    cmap = plt.get_cmap("Greys").copy()
    cmap.set_bad((0.85, 0.9, 1.0))
    ax.imshow(shown[::-1, ::-1], extent=(extent[3], extent[2], extent[0], extent[1]), cmap=cmap, vmin=0, vmax=100,
              interpolation="nearest")
    topics = {"/lidar/points_clean", "/eval/occupancy_gt"}
    avail = {t: _messages(input_bag, t) for t in topics}
    if avail["/eval/occupancy_gt"]:
        gt = read_points(_nearest(avail["/eval/occupancy_gt"], stamp))
        obj = gt["label"] >= 2
        ax.scatter(gt["y"][obj], gt["x"][obj], s=0.4, c="tab:red", alpha=0.25, label="ground-truth objects")
    if avail["/lidar/points_clean"]:
        from rolls_core.data.bags import static_transforms

        msg = _nearest(avail["/lidar/points_clean"], stamp)
        lid = read_points(msg)
        xyz = np.stack([lid["x"], lid["y"], lid["z"]], axis=1).astype(np.float64)
        t = static_transforms(input_bag).lookup(g.frame_id, msg.header.frame_id)  # the scan into the grid frame
        xyz = xyz if t is None else xyz @ t[:3, :3].T + t[:3, 3]
        keep = (xyz[:, 0] >= extent[0]) & (xyz[:, 0] < extent[1]) & (np.abs(xyz[:, 1]) < extent[3])
        ax.scatter(xyz[keep, 1][::3], xyz[keep, 0][::3], s=0.3, c="tab:blue", alpha=0.3, label="LiDAR (clean)")
    ax.set_xlim(extent[3], extent[2])
    ax.set_ylim(extent[0], extent[1])
    ax.set_xlabel("y (m, left)")
    ax.set_ylabel("x (m, forward)")
    ax.set_title(f"/rolls/occupancy (black = occupied, blue = unknown) at {stamp / 1e9:.2f} s\n"
                 f"frame {g.frame_id}, {X}x{Y} cells of {g.resolution:g} m")
    ax.legend(loc="lower left", markerscale=8, fontsize=8)
    paths.append(_save(fig, out / "occupancy.png"))
    plt.close(fig)

    heights = _messages(outputs, "/rolls/height")
    if heights:
        h = image_to_numpy(_nearest(heights, stamp)).astype(float)
        fig, ax = plt.subplots(figsize=(7, 6))
        im = ax.imshow(np.where(g.grid < 0, np.nan, h)[::-1, ::-1], extent=(extent[3], extent[2], extent[0],
                       extent[1]), cmap="viridis", interpolation="nearest")
        fig.colorbar(im, ax=ax, label="height (m, grid frame z)")
        ax.set_xlabel("y (m, left)")
        ax.set_ylabel("x (m, forward)")
        ax.set_title("/rolls/height (32FC1), cells in the radar's field of view")
        paths.append(_save(fig, out / "height.png"))
        plt.close(fig)

    occ3d = _messages(outputs, "/rolls/occupancy_3d")
    if occ3d:
        pts = read_points(_nearest(occ3d, stamp))
        fig, ax = plt.subplots(figsize=(9, 3.5))
        sc = ax.scatter(pts["x"], pts["z"], c=pts["prob"], s=2, cmap="magma_r", vmin=0.5, vmax=1.0)
        fig.colorbar(sc, ax=ax, label="occupancy probability")
        ax.set_xlabel("x (m, forward)")
        ax.set_ylabel("z (m)")
        ax.set_title(f"/rolls/occupancy_3d side view: {len(pts)} occupied voxel centres")
        paths.append(_save(fig, out / "occupancy_3d.png"))
        plt.close(fig)

    # published only when the model has a BEV segmentation head (the bundled default has one)
    seg = _messages(outputs, "/rolls/bev_segmentation/color")
    if seg:
        from rolls_core.eval.palette import CLASS_COLORS
        from rolls_core.model.downstream import CLASS_NAMES
        from matplotlib.patches import Patch

        rgb = image_to_numpy(_nearest(seg, stamp)).astype(float) / 255.0
        rgb[g.grid < 0] = (0.85, 0.9, 1.0)  # outside the radar's field of view
        fig, ax = plt.subplots(figsize=(7, 7))
        ax.imshow(rgb[::-1, ::-1], extent=(extent[3], extent[2], extent[0], extent[1]), interpolation="nearest")
        ax.legend(handles=[Patch(color=np.asarray(CLASS_COLORS[k]) / 255.0, label=name)
                           for k, name in enumerate(CLASS_NAMES) if k < len(CLASS_COLORS)],
                  loc="lower left", fontsize=8)
        ax.set_xlabel("y (m, left)")
        ax.set_ylabel("x (m, forward)")
        ax.set_title("/rolls/bev_segmentation/color (rgb8), blue-grey = outside the field of view")
        paths.append(_save(fig, out / "bev_segmentation.png"))
        plt.close(fig)
    return paths


def latency_summary(outputs: Path, radar_count: int, wall: float) -> dict:
    diags = _messages(outputs, "/diagnostics")
    grids = _messages(outputs, "/rolls/occupancy")
    values = {kv.key: kv.value for kv in diags[-1][1].status[0].values} if diags else {}
    num = {k: float(v) for k, v in values.items() if _is_number(v)}
    return {"radar_clouds_played": radar_count, "grids_recorded": len(grids), "play_wall_s": round(wall, 2),
            "node_latency_p50_ms": num.get("latency_p50_ms"), "node_latency_p99_ms": num.get("latency_p99_ms"),
            "predict_p50_ms": num.get("predict_p50_ms"),
            "outside_predictor_p50_ms": num.get("outside_predictor_p50_ms"),
            "queue_wait_p50_ms": num.get("queue_wait_p50_ms"),
            "clouds_received": num.get("clouds_received"), "clouds_processed": num.get("clouds_processed"),
            "clouds_dropped": num.get("clouds_dropped", 0.0), "input_rate_hz": num.get("input_rate_hz"),
            "errors_total": num.get("errors_total"), "model_id": values.get("model_id")}


def _is_number(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False


def main(argv=None) -> int:
    args = parse_args(argv)
    t_start = time.perf_counter()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    bag = args.bag.resolve() if args.bag else simulate(out, args.frames, args.weather, args.seed)

    from rolls_ros.replay import play_live, radar_messages

    radar_count = sum(1 for _ in radar_messages(bag, "/radar/points"))
    recorded = out / "node_outputs"
    if recorded.exists():
        import shutil

        shutil.rmtree(recorded)
    domain = random.randint(100, 200)  # private: other nodes on this machine must not feed it
    node = NodeProcess(domain, args.checkpoint)
    try:
        node.wait_ready()
        log(f"playing {radar_count} radar clouds of {bag} over DDS (domain {domain})")
        summary = play_live(bag, "/radar/points", rate=args.rate, record_out=recorded, record_wait=2.0,
                            domain_id=domain)
    finally:
        status = node.stop()
    if "Traceback" in "".join(node.lines):
        raise SystemExit("demo: the node printed a traceback")
    log(f"node stopped (exit status {status}); recorded {summary['recorded']} messages into {recorded}")
    paths = figures(bag, recorded, out)
    lat = latency_summary(recorded, radar_count, summary["wall_s"])
    lat["demo_total_s"] = round(time.perf_counter() - t_start, 1)
    from rolls_core.atomic import atomic_file

    with atomic_file(out / "latency.json", "w") as f:
        f.write(json.dumps(lat, indent=2) + "\n")
    md = ["# rolls demo: latency summary", "", f"input: `{bag}`", "", "| figure | value |", "|---|---|"]
    md += [f"| {k} | {v:.2f} |" if isinstance(v, float) else f"| {k} | {v} |" for k, v in lat.items()]
    with atomic_file(out / "latency.md", "w") as f:
        f.write("\n".join(md) + "\n")
    for p in paths + [out / "latency.md", out / "latency.json"]:
        log(f"wrote {p}")
    print("\n".join(md[4:]))
    return 0 if status == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
