"""Measure :func:`rolls_core.eval.render.render_depth` on 100k LiDAR-like rays per frame.

``python -m rolls_core.eval.render_speed [--rays N] [--runs R] [--json]`` prints one row per
scene with the median and p99 wall time and the median CPU time of the skipping renderer, and
of the dense reference (every sample evaluated, ``skip_empty=False``) in the same process, and
the CPU-time ratio. Scenes on the paper
grid: ``street`` (soft ground, two walls, 30 boxes), ``clutter`` (a ground layer plus 1 % random
occupied voxels, the worst case for skipping), ``empty`` (one occupied voxel). The evaluation
points lie on the scene's own surfaces, as a real evaluation scan's do.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from ..benchmarks import environment, measure
from ..grid import GridSpec
from .render import ray_box_intersection, render_depth


def scenes(grid: GridSpec, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Occupancy grids ``[X, Y, Z]`` float32 of the three scenes (module docstring)."""
    zc = grid.axis_centers(2)
    street = np.broadcast_to(np.clip(1 - (zc + 1.7) / 0.6, 0, 1), grid.shape).astype(np.float32)
    street[:, -18:], street[:, :15], street[-8:] = 0.9, 0.9, 0.9
    X, Y, _ = grid.shape
    for i, j in rng.integers(0, [X - 8, Y - 8], size=(30, 2)):
        street[i:i + 5, j:j + 4, 2:9] = 0.95
    clutter = np.zeros(grid.shape, np.float32)
    clutter[:, :, 3] = 0.9
    clutter[rng.random(grid.shape) < 0.01] = 0.7
    empty = np.zeros(grid.shape, np.float32)
    empty[X // 2, Y // 2, grid.shape[2] // 2] = 1.0
    return {"street": street, "clutter": clutter, "empty": empty}


def lidar_like_points(occ: np.ndarray, grid: GridSpec, n: int, rng: np.random.Generator) -> np.ndarray:
    """``[~n, 3]`` points where rays of a forward 180 deg, -17..+9 deg scan meet ``occ``."""
    az = rng.uniform(-np.pi / 2, np.pi / 2, n)
    el = rng.uniform(-0.3, 0.15, n)
    dirs = np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    _, t_exit = ray_box_intersection(np.zeros(3), dirs, grid.lower, grid.upper)
    far = dirs * (0.999 * t_exit[:, None])
    r = render_depth(occ, grid, np.zeros(3), far)
    return r.rendered_points() * 0.999  # just in front of the surface, inside the grid


def cpu_ms(fn, runs: int) -> float:
    """Median process CPU time (ms) of ``fn()``: unlike wall time, it does not grow while other
    processes hold the cores, so it is the steadier figure on a shared machine."""
    times = []
    for _ in range(runs):
        t0 = time.process_time()
        fn()
        times.append((time.process_time() - t0) * 1e3)
    return float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rays", type=int, default=100_000)
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    grid = GridSpec()
    rng = np.random.default_rng(0)
    origin = np.zeros(3)
    rows = []
    for name, occ in scenes(grid, rng).items():
        pts = lidar_like_points(occ, grid, args.rays, rng)
        def fast_fn():
            return render_depth(occ, grid, origin, pts)

        def dense_fn():
            return render_depth(occ, grid, origin, pts, skip_empty=False)

        fast, dense = measure(fast_fn, runs=args.runs, warmup=1), measure(dense_fn, runs=args.runs, warmup=1)
        fast_cpu, dense_cpu = cpu_ms(fast_fn, args.runs), cpu_ms(dense_fn, args.runs)
        rows.append({"scene": name, "rays": len(pts), "hit_fraction": round(float(fast_fn().hit.mean()), 3),
                     "p50_ms": round(fast["p50_ms"], 1), "p99_ms": round(fast["p99_ms"], 1),
                     "cpu_ms": round(fast_cpu, 1), "dense_p50_ms": round(dense["p50_ms"], 1),
                     "dense_cpu_ms": round(dense_cpu, 1), "speedup_cpu": round(dense_cpu / fast_cpu, 2)})
    result = {"table": rows, "environment": environment()}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"render_depth, {grid.shape} grid, numpy (single thread); {result['environment']}")
        print(f"{'scene':8s} {'rays':>7s} {'hit':>5s} {'p50 ms':>7s} {'p99 ms':>7s} {'cpu ms':>7s} "
              f"{'dense p50':>9s} {'dense cpu':>9s} {'speedup':>7s}")
        for r in rows:
            print(f"{r['scene']:8s} {r['rays']:7d} {r['hit_fraction']:5.2f} {r['p50_ms']:7.1f} {r['p99_ms']:7.1f} "
                  f"{r['cpu_ms']:7.1f} {r['dense_p50_ms']:9.1f} {r['dense_cpu_ms']:9.1f} {r['speedup_cpu']:7.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
