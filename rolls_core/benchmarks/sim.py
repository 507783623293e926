"""``rolls bench --suite sim``: simulator speed (DESIGN.md section 9).

Rows, all in one process on the same ``urban`` frame (seed 1, frame 10):

* ``raycast numpy`` / ``raycast embree``: the two ray casters compared, nearest hit of the
  128 x 1024 LiDAR rays (rays/s); Embree's per-frame scene build (objects move) is timed
  separately and together with the cast; ``agree`` is the fraction of rays whose hits agree
  within 5 cm (tessellation of cylinders, canopies and the ground explains the rest).
* ``lidar scan``, ``radar scan``, ``occupancy gt``: one sensor scan with the chosen (numpy)
  caster, fog weather included.
* ``frame``: LiDAR + radar + ground truth, i.e. one simulated frame (frames/s), against the
  >= 5 frames/s target (goal 20). ``simulate_bag`` adds message serialization and writing.
"""
from __future__ import annotations

import os
import time

import numpy as np

from . import measure


def run(quick: bool) -> dict:
    from ..sim import SimConfig, Simulator
    from ..sim.groundtruth import occupancy_labels
    from ..sim.lidar import simulate_lidar
    from ..sim.raycast import cast

    runs, warm = (3, 1) if quick else (30, 3)
    load_start = os.getloadavg()  # a shared machine: the load says how much the timings mean
    sim = Simulator(SimConfig(scenario="urban", weather="fog", frames=50, seed=1))
    k = 10
    t = float(sim.lidar_times()[k])
    pose = sim.ego.state(t).pose @ sim.base_lidar
    scene = sim.world.snapshot(t)
    grid = sim.lidar_rays
    lcfg = sim.cfg.lidar
    n_rays = grid.num_rays
    rows, notes = [], []

    def timed(fn):
        """``measure`` plus ``cpu_ms``: mean process CPU time per call, all threads (less
        sensitive than wall time to other jobs on a shared machine)."""
        cpu = []

        def call():
            c0 = time.process_time()
            fn()
            cpu.append(time.process_time() - c0)

        r = measure(call, runs, warm)
        r["cpu_ms"] = float(np.mean(cpu[warm:]) * 1e3)
        return r

    def rate(row, items, unit):
        row[unit] = items / (row["p50_ms"] / 1e3)
        row[unit.replace("_per_s", "_per_cpu_s")] = items / (row["cpu_ms"] / 1e3)
        return row

    np_hits = cast(scene, pose.trans, pose.rot, grid, lcfg.min_range, lcfg.max_range)
    r = timed(lambda: cast(scene, pose.trans, pose.rot, grid, lcfg.min_range, lcfg.max_range))
    rows.append(rate({"name": "raycast numpy (analytic, culled)", **r}, n_rays, "rays_per_s"))
    try:
        from ..sim.embree_caster import EmbreeCaster

        caster = EmbreeCaster(scene, pose.trans, lcfg.max_range)
        em_hits = caster.cast(pose.trans, pose.rot, grid, lcfg.min_range, lcfg.max_range)
        r = timed(lambda: caster.cast(pose.trans, pose.rot, grid, lcfg.min_range, lcfg.max_range))
        rows.append(rate({"name": "raycast embree (cast only)", **r}, n_rays, "rays_per_s"))
        r = timed(lambda: EmbreeCaster(scene, pose.trans, lcfg.max_range))
        rows.append({"name": f"embree scene build ({len(caster.triangles)} triangles)", **r})
        r = timed(lambda: EmbreeCaster(scene, pose.trans, lcfg.max_range).cast(
            pose.trans, pose.rot, grid, lcfg.min_range, lcfg.max_range))
        rows.append(rate({"name": "raycast embree (build + cast)", **r}, n_rays, "rays_per_s"))
        a = np.full(n_rays, np.inf)
        b = np.full(n_rays, np.inf)
        a[np_hits.ray], b[em_hits.ray] = np_hits.t, em_hits.t
        both_miss = np.isinf(a) & np.isinf(b)
        with np.errstate(invalid="ignore"):  # inf - inf where both miss
            agree = float(np.mean(both_miss | (np.abs(a - b) < 0.05)))
        notes.append(f"numpy vs embree: {agree:.1%} of rays agree within 5 cm (tessellation)")
    except ImportError as exc:
        notes.append(f"embree comparison skipped: {exc}")

    weather = sim.weather
    rng = np.random.default_rng(0)
    r = timed(lambda: simulate_lidar(scene, pose.trans, pose.rot, lcfg, grid, weather, rng))
    rows.append(rate({"name": "lidar scan 128x1024 (fog)", **r}, 1, "frames_per_s"))
    r = timed(lambda: sim.radar_frame(k))
    rows.append(rate({"name": "radar scan", **r}, 1, "frames_per_s"))
    r = timed(lambda: occupancy_labels(scene, pose.trans, pose.rot, sim.grid))
    rows.append(rate({"name": "occupancy gt (128x128x15)", **r}, 1, "frames_per_s"))

    def frame():
        sim.lidar_frame(k)
        sim.radar_frame(k)

    r = timed(frame)
    rows.append(rate({"name": "frame: lidar + radar + gt", **r}, 1, "frames_per_s"))
    if not quick:
        import tempfile

        from ..sim import simulate_bag

        with tempfile.TemporaryDirectory() as tmp:
            s = simulate_bag(SimConfig(scenario="urban", weather="fog", frames=50, seed=1), os.path.join(tmp, "b"),
                             progress=False)
        rows.append({"name": "simulate_bag urban fog 50 frames", "p50_ms": s["wall_s"] * 1e3 / 50,
                     "frames_per_s": s["frames_per_s"], "runs": 1})
    if not quick:
        with tempfile.TemporaryDirectory() as tmp:
            s = simulate_bag(SimConfig(scenario="urban", weather="fog", frames=50, seed=1), os.path.join(tmp, "b"),
                             progress=False, workers=2)
        rows.append({"name": "simulate_bag urban fog 50 frames, 2 workers", "p50_ms": s["wall_s"] * 1e3 / 50,
                     "frames_per_s": s["frames_per_s"], "runs": 1})
    notes.append("target >= 5 frames/s, goal 20 (radar + 128x1024 LiDAR, urban); numpy is single-threaded, "
                 "embree uses all cores")
    notes.append("load average (1, 5, 15 min) at the end: " + ", ".join(f"{v:.2f}" for v in os.getloadavg()))
    return {"table": rows, "notes": notes, "load_avg_start": load_start}
