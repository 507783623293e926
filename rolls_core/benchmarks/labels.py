"""``rolls bench --suite labels``: pseudo-label generation frames/s and loader samples/s.

* ``label_frame``: the whole per-frame labelling of ``rolls labels`` (queries, height map,
  radar mask, LiDAR subsample + float16) on a 128-beam x 1024-step scan (the simulator's
  OS1-128-like LiDAR) of an analytic street: ground plane 1.8 m below the sensor, facades
  6-14 m to either side, and boxes. Target >= 50 frames/s, goal 200.
* ``label_frame`` with LiDAR-label ground truth (a real bag's per-point ``label`` field, no GT
  topic: voxel vote + observed-free ray samples of ``data.label_rays`` rays, unknown elsewhere),
  and that ground truth alone, on the same scan labelled ground below 1.7 m, building above;
  on the simulated bag below, its agreement with the simulator's GT (:func:`lidar_label_agreement`).
* its parts, and the reference: a per-point Python loop for the height map (the naive path),
  timed in the same process on a 10 000-point slice and scaled.
* ``rolls labels`` end to end (bag reading, decoding, pairing, labelling with GT, shard
  writing) on a bag from the simulator (its default 128-beam LiDAR), frames/s.
* ``loader``: :class:`RollsDataset` + :func:`collate` through a DataLoader with 2 workers,
  batch 16, default grid (128 x 128) and 8192 queries, with and without augmentation.
"""
from __future__ import annotations

import copy
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from . import environment, measure


SENSOR_HEIGHT = 1.8  # m: the street scan's LiDAR above the ground


def street_scan(beams: int = 128, steps: int = 1024, seed: int = 0) -> np.ndarray:
    """``[beams * steps, 5]`` float32 LiDAR scan (x y z intensity 0) of an analytic street, in a
    ground-aligned base frame (the ground at z = 0) with the LiDAR at ``(0, 0, SENSOR_HEIGHT)``."""
    rng = np.random.default_rng(seed)
    el = np.radians(np.linspace(-22.5, 22.5, beams))[:, None]
    az = np.linspace(-np.pi, np.pi, steps, endpoint=False)[None, :]
    d = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), -1).reshape(-1, 3)
    t = np.full(d.shape[0], np.inf)
    down = d[:, 2] < -1e-6
    t[down] = -SENSOR_HEIGHT / d[down, 2]  # ground plane, SENSOR_HEIGHT below the LiDAR
    for side, dist in ((1, rng.uniform(6, 14)), (-1, rng.uniform(6, 14))):  # facades y = +-dist
        hit = d[:, 1] * side > 1e-6
        t = np.where(hit, np.minimum(t, dist / np.abs(np.where(hit, d[:, 1], 1.0))), t)
    for _ in range(30):  # boxes (cars, kiosks): slab test
        lo = np.array([rng.uniform(-40, 60), rng.uniform(-8, 8), -SENSOR_HEIGHT])
        hi = lo + [rng.uniform(2, 5), rng.uniform(1.5, 2.5), rng.uniform(1.2, 3)]
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = lo / d, hi / d
        tn = np.nanmax(np.minimum(t1, t2), axis=1)
        tf = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tn <= tf) & (tn > 0)
        t = np.where(hit, np.minimum(t, tn), t)
    ok = np.isfinite(t) & (t < 120)
    p = d[ok] * (t[ok] + rng.normal(0, 0.02, ok.sum()))[:, None] + [0.0, 0.0, SENSOR_HEIGHT]
    return np.concatenate([p, rng.uniform(0, 255, (p.shape[0], 1)), np.zeros((p.shape[0], 1))], 1).astype(np.float32)


def radar_scan(lidar: np.ndarray, n: int = 400, seed: int = 0) -> np.ndarray:
    """``[n, 5]`` radar-like points: a noisy subset of the LiDAR surfaces with power and Doppler."""
    rng = np.random.default_rng(seed)
    front = lidar[lidar[:, 0] > 1]
    p = front[rng.integers(0, front.shape[0], n), :3] + rng.normal(0, 0.15, (n, 3))
    return np.concatenate([p, rng.uniform(0, 40, (n, 1)), rng.normal(0, 3, (n, 1))], 1).astype(np.float32)


def _naive_height_map(points: np.ndarray, grid) -> np.ndarray:
    h = np.full(grid.bev_shape, -np.inf)
    lo, v, (nx, ny, nz) = grid.lower, grid.voxel, grid.shape
    for x, y, z in points[:, :3]:
        i, j, k = int(math.floor((x - lo[0]) / v[0])), int(math.floor((y - lo[1]) / v[1])), int(math.floor((z - lo[2]) / v[2]))
        if 0 <= i < nx and 0 <= j < ny and 0 <= k < nz and z > h[i, j]:
            h[i, j] = z
    return h


def _loader_rate(cache: Path, augment, batches: int, workers: int = 2) -> float:
    import torch

    from ..data import RollsDataset, collate

    ds = RollsDataset(cache, augment=augment)
    loader = torch.utils.data.DataLoader(ds, batch_size=16, shuffle=True, num_workers=workers, collate_fn=collate,
                                         persistent_workers=True)
    it = iter(loader)
    next(it)  # workers started and warm
    n, t0 = 0, time.perf_counter()
    done = 0
    while done < batches:
        try:
            b = next(it)
        except StopIteration:
            it = iter(loader)
            continue
        n += b["queries"].shape[0]
        done += 1
    return n / (time.perf_counter() - t0)


def lidar_label_agreement(gt_cache: Path, lidar_cache: Path) -> dict:
    """How well LiDAR-label ground truth matches the simulator's, over the frames of two caches of
    one bag (built with the GT topic, and with it withheld): fractions of the hit voxels occupied
    in the simulator GT and with its class, of the observed-free voxels free, of the known BEV
    columns equal; and the share of unknown voxels."""
    from ..data import RollsDataset
    from ..errors import RollsError
    from ..labels.semantic import OCCUPIED_UNLABELED, UNKNOWN

    a, b = RollsDataset(gt_cache), RollsDataset(lidar_cache)
    c = np.zeros(9)
    for i in range(len(a)):
        fa, fb = a.frame(i), b.frame(i)
        if fa["frame_id"] != fb["frame_id"]:
            raise RollsError(f"lidar_label_agreement: frame {i} is {fa['frame_id']} in one cache, "
                             f"{fb['frame_id']} in the other")
        s_occ, occ, s_bev, bev = fa["occ_gt"], fb["occ_gt"], fa["bev_labels"], fb["bev_labels"]
        hit = (occ != 0) & (occ != UNKNOWN)
        lab = hit & (occ != OCCUPIED_UNLABELED)
        free, col = occ == 0, bev != UNKNOWN
        c += [hit.sum(), (hit & (s_occ > 0)).sum(), lab.sum(), (lab & (occ == s_occ)).sum(), free.sum(),
              (free & (s_occ == 0)).sum(), col.sum(), (col & (bev == s_bev)).sum(), (occ == UNKNOWN).mean()]
    return {"frames": len(a), "hit_voxels_occupied_in_gt": c[1] / c[0], "hit_voxels_same_class": c[3] / c[2],
            "observed_free_voxels_free_in_gt": c[5] / c[4], "known_bev_columns_equal": c[7] / c[6],
            "unknown_voxel_share": c[8] / len(a), "hit_voxels_per_frame": c[0] / len(a),
            "observed_free_voxels_per_frame": c[4] / len(a)}


def run(quick: bool = False) -> dict:
    from ..data import AugmentConfig, LabelsConfig, build_cache
    from ..data.cache import BagFrames
    from ..labels.frame import frame_rng, label_frame, lidar_occupancy_gt
    from ..labels import height_map, occupancy_queries, radar_mask

    cfg = LabelsConfig()
    grid = cfg.grid
    scan = street_scan()
    radar = radar_scan(scan)
    origin = np.array([0.0, 0.0, SENSOR_HEIGHT])
    in_grid = scan[grid.in_bounds(scan)]
    runs = 10 if quick else 100
    rows = []

    def row(name, stats, points, note=""):
        rows.append({"stage": name, "points": points, "p50_ms": stats["p50_ms"], "p99_ms": stats["p99_ms"],
                     "frames_per_s": 1e3 / stats["p50_ms"], "note": note})

    rng = np.random.default_rng(0)
    full = measure(lambda: label_frame(radar, scan, origin, cfg, rng, "bench:0"), runs=runs, warmup=3)
    row("label_frame (all of it)", full, scan.shape[0], "target >= 50/s, goal 200/s")
    classes = np.where(scan[:, 2] < 0.1, 1, 2).astype(np.uint8)  # ground / building
    d = cfg.data
    row("label_frame + LiDAR-label GT", measure(lambda: label_frame(radar, scan, origin, cfg, rng, "bench:0",
                                                                    lidar_labels=classes), runs=runs, warmup=3),
        scan.shape[0], f"{d.label_rays} rays, step {grid.voxel.min() / 2:g} m")
    row("LiDAR-label GT alone (vote + observed free)",
        measure(lambda: lidar_occupancy_gt(scan, classes, origin, grid, rng, d.label_rays, d.label_free_margin),
                runs=runs, warmup=3), scan.shape[0])
    row("occupancy_queries", measure(lambda: occupancy_queries(scan, origin, rng, cfg.queries, grid), runs=runs,
                                     warmup=3), scan.shape[0], f"Q = {cfg.queries.num_queries}")
    row("height_map", measure(lambda: height_map(in_grid, grid), runs=runs, warmup=3), in_grid.shape[0])
    row("radar_mask", measure(lambda: radar_mask(radar, grid), runs=runs, warmup=3), radar.shape[0])
    part = in_grid[:10_000]
    naive = measure(lambda: _naive_height_map(part, grid), runs=3 if quick else 10, warmup=1)
    scale = in_grid.shape[0] / part.shape[0]
    naive = {k: v * scale if k.endswith("_ms") else v for k, v in naive.items()}
    row("height_map naive loop (reference)", naive, in_grid.shape[0], "per-point Python, scaled from 10k points")
    speedup = naive["p50_ms"] / next(r["p50_ms"] for r in rows if r["stage"] == "height_map")

    # ---- end to end on a simulated 128-beam bag: read + decode + pair + label + write -----
    e2e_rows = []
    with tempfile.TemporaryDirectory() as tmp:
        from ..sim import SimConfig, simulate_bag

        frames = 5 if quick else 20
        simulate_bag(SimConfig(frames=frames), Path(tmp) / "sim", progress=False)
        # GT topic, then the same bag with it withheld: GT from the LiDAR's label field
        lidar_gt = copy.deepcopy(cfg)
        lidar_gt.data.gt_topic = "/withheld"
        for name, c in (("GT topic", cfg), ("LiDAR-label GT", lidar_gt)):
            t0 = time.perf_counter()
            man = build_cache([Path(tmp) / "sim"], Path(tmp) / f"cache_{len(e2e_rows)}", c, progress=False,
                              log=lambda m: None)
            dt = time.perf_counter() - t0
            e2e_rows.append({"stage": f"rolls labels end to end (simulated bag, {name})", "points": "",
                             "p50_ms": 1e3 * dt / man["frames"], "frames_per_s": man["frames"] / dt,
                             "note": f"{man['frames']} radar frames, {man['bags'][0]['lidar_scans']} LiDAR scans, "
                                     f"gt_source {man['bags'][0]['gt_source']}"})
        agreement = lidar_label_agreement(Path(tmp) / "cache_0", Path(tmp) / "cache_1")

    # ---- loader -------------------------------------------------------------------------
    n_frames = 32 if quick else 64
    loader_rows = []
    with tempfile.TemporaryDirectory() as tmp:
        fake = Path(tmp) / "bench.mcap"
        fake.write_bytes(b"")
        frames = (label_frame(radar_scan(scan, seed=i), street_scan(seed=i % 4), origin, cfg,
                              frame_rng(0, "bench", i), f"bench:{i}") for i in range(n_frames))
        build_cache([fake], Path(tmp) / "cache", cfg, progress=False, log=lambda m: None,
                    reader=lambda bag, stem, c: BagFrames(frames, {}))
        for name, aug in (("no augmentation", None), ("mirror + yaw + dropout", AugmentConfig())):
            rate = _loader_rate(Path(tmp) / "cache", aug, batches=4 if quick else 16)
            loader_rows.append({"stage": f"loader, 2 workers, batch 16, {name}", "points": "",
                                "samples_per_s": rate})
    return {
        "table": rows + e2e_rows + loader_rows,
        "notes": [f"scan: 128 beams x 1024 steps = {scan.shape[0]} points, {in_grid.shape[0]} in the grid; "
                  f"height map {speedup:.0f}x faster than the per-point loop; OMP_NUM_THREADS="
                  f"{os.environ.get('OMP_NUM_THREADS', 'unset')}",
                  "LiDAR-label GT vs the simulator's GT (same bag): " + ", ".join(
                      f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in agreement.items())],
        "label_frames_per_s": 1e3 / full["p50_ms"],
        "label_frames_per_s_lidar_gt": rows[1]["frames_per_s"],
        "end_to_end_frames_per_s": e2e_rows[0]["frames_per_s"],
        "end_to_end_frames_per_s_lidar_gt": e2e_rows[1]["frames_per_s"],
        "lidar_label_agreement": agreement,
        "loader_samples_per_s": {r["stage"]: r["samples_per_s"] for r in loader_rows},
        "environment": environment(),
    }
