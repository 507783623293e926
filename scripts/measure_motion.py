"""Measure radar motion on the simulator: Doppler ego-velocity, moving detections, K-scan density.

    python scripts/measure_motion.py [--scenario urban] [--frames 30] [--radar default ti_iwr6843]
                                     [--bag BAG [--sensor NAME]] [--out metrics.json]

Per radar preset, the simulator runs in-process (radar scans only; the truth is the simulator's
own state) and every scan goes through :class:`rolls_core.temporal.TemporalInput` as the node runs it:

* ``ego_velocity_error_median`` (m/s): |Doppler ego-velocity - the true radar velocity| without
  odometry (the truth is /odom's twist moved to the radar mount, as a bag carries it); planar
  fits (``ti_iwr6843``) compare x and y only;
* ``dynamic_precision``, ``dynamic_recall``: per point within 30 m of the radar; truth: a detection
  on an object faster than 1 m/s (ghosts and clutter flagged moving count as false positives;
  detections on objects moving at 1 m/s or less count neither way), with the ego velocity from
  the Doppler fit; ``*_odom``: from /odom's twist;
  ``dynamic_object_recall``: the share of such objects with a radar point that have one flagged;
* ``points_k1``, ``points_k5``: mean points per model input with K = 1 and K = 5 (odometry);
* ``process_ms_k1``, ``process_ms_k5``: p50 of TemporalInput.process.

``--bag``: also the ego-velocity error of the Doppler fit against the bag's own ``/odom`` (decoded
through the sensor preset, ``--sensor``, default the bag's).
Prints one JSON object (and writes it to ``--out``, temp name then rename).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rolls_core.eval.dynamic import FAST_MPS as FAST, NEAR_M as NEAR  # noqa: E402
from rolls_core.geometry import make_transform  # noqa: E402
from rolls_core.grid import GridSpec  # noqa: E402
from rolls_core.motion import sensor_velocity  # noqa: E402
from rolls_core.temporal import TemporalInput  # noqa: E402

PLANAR = {"ti_iwr6843"}  # presets whose elevation is too coarse for a 3D fit


def _rigid4(r) -> np.ndarray:
    return make_transform(r.trans, r.rot)


def measure_preset(scenario: str, frames: int, preset: str, seed: int) -> dict:
    from rolls_core.sim import SimConfig
    from rolls_core.sim.simulate import Simulator, radar_owner

    sim = Simulator(SimConfig(scenario=scenario, frames=frames, seed=seed, radar_preset=preset))
    e = _rigid4(sim.base_radar)
    planar = preset in PLANAR
    sigma, el_sigma = float(sim.radar.doppler_noise), float(sim.radar.elevation_noise_deg)
    no_odom = TemporalInput(sim.grid, e, k=1, planar=planar, doppler_sigma=sigma, elevation_sigma_deg=el_sigma)
    k1 = TemporalInput(sim.grid, e, k=1, planar=planar, doppler_sigma=sigma, elevation_sigma_deg=el_sigma)
    k5 = TemporalInput(sim.grid, e, k=5, planar=planar, doppler_sigma=sigma, elevation_sigma_deg=el_sigma)
    odom_t = sim.odom_times()
    errs, n1, n5, ms1, ms5 = [], [], [], [], []
    tp, fp, fn = np.zeros(2, int), np.zeros(2, int), np.zeros(2, int)  # without, with odometry
    seen_objects, hit_objects = set(), set()
    fed = 0
    for m, t in enumerate(sim.radar_times()):
        fr = sim.radar_frame(m)
        stamp = fr.stamp_ns
        while fed < len(odom_t) and odom_t[fed] <= t:  # /odom up to the scan's time, as a bag plays it
            st = sim.ego.state(float(odom_t[fed]))
            twist = np.concatenate([st.pose.rot.T @ st.velocity, st.pose.rot.T @ st.omega])
            for ti in (k1, k5):
                ti.odom.add(sim.stamp(float(odom_t[fed])), _rigid4(st.pose), twist)
            fed += 1
        s = fr.scan.points
        pts = np.column_stack([s["x"], s["y"], s["z"], s["power"], s["doppler"]]).astype(np.float32)
        st = sim.ego.state(float(t))
        truth = sensor_velocity(e, st.pose.rot.T @ st.velocity, st.pose.rot.T @ st.omega)
        out = no_odom.process(pts, stamp)
        if out.status["ego_velocity"] is not None:
            diff = np.asarray(out.status["ego_velocity"]) - truth
            errs.append(float(np.linalg.norm(diff[:2] if planar else diff)))
        else:
            errs.append(float("nan"))
        # the moving-point truth, scored on the no-odometry (Doppler) path
        owner, speed = radar_owner(sim.world.snapshot(float(t)), fr.scan, fr.pose), fr.truth_speed
        near = np.linalg.norm(pts[:, :3], axis=1) <= NEAR
        truth_mov = (speed > FAST) & near
        owner[~truth_mov] = -1
        pred = out.moving & near & ~((speed > 0) & (speed <= FAST))  # slower movers: neither right nor wrong
        seen_objects.update(int(o) for o in np.unique(owner[truth_mov]))
        hit_objects.update(int(o) for o in np.unique(owner[truth_mov & pred]))
        for ti, counts, ms in ((k1, n1, ms1), (k5, n5, ms5)):
            t0 = time.perf_counter()
            o = ti.process(pts, stamp)
            ms.append((time.perf_counter() - t0) * 1e3)
            counts.append(len(o.points))
            if ti is k1:
                pred_odom = o.moving & near & ~((speed > 0) & (speed <= FAST))
        for i, pr in enumerate((pred, pred_odom)):
            tp[i] += int(np.sum(pr & truth_mov))
            fp[i] += int(np.sum(pr & ~truth_mov))
            fn[i] += int(np.sum(~pr & truth_mov))
    errs = np.asarray(errs)
    return {"preset": preset, "scans": int(len(errs)), "ego_velocity_error_median": float(np.nanmedian(errs)),
            "ego_velocity_error_p90": float(np.nanpercentile(errs, 90)), "ego_fit_failures": int(np.isnan(errs).sum()),
            "dynamic_precision": float(tp[0] / max(tp[0] + fp[0], 1)),
            "dynamic_recall": float(tp[0] / max(tp[0] + fn[0], 1)),
            "dynamic_precision_odom": float(tp[1] / max(tp[1] + fp[1], 1)),
            "dynamic_recall_odom": float(tp[1] / max(tp[1] + fn[1], 1)),
            "dynamic_object_recall": len(hit_objects) / max(len(seen_objects), 1), "moving_objects": len(seen_objects),
            "points_k1": float(np.mean(n1)), "points_k5": float(np.mean(n5[5:] if len(n5) > 5 else n5)),
            "process_ms_k1": float(np.median(ms1)), "process_ms_k5": float(np.median(ms5))}


def measure_bag(bag: Path, sensor: str | None) -> dict:
    """Doppler fit of each radar cloud (no odometry) against the bag's /odom twist at its stamp."""
    from rosbags.highlevel import AnyReader

    from rolls_core.data.bags import static_transforms
    from rolls_core.sensors import bag_sensor, load_sensor
    from rolls_core.motion import OdometryBuffer
    from rolls_core.temporal import odometry_to_pose

    name = sensor or bag_sensor(bag) or "sim"
    preset = load_sensor(name)
    e = static_transforms(bag).lookup("base_link", "radar")
    ti = TemporalInput(GridSpec(), e, k=1,
                       planar=name in PLANAR)
    odom = OdometryBuffer(max_age_s=1e9)
    clouds = []
    with AnyReader([Path(bag)]) as reader:
        for conn, _, raw in reader.messages(connections=[c for c in reader.connections
                                                          if c.topic in ("/odom", "/radar/points")]):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/odom":
                odom.add(*odometry_to_pose(msg))
            else:
                clouds.append(msg)
    errs = []
    for msg in clouds:
        st = msg.header.stamp
        stamp = int(st.sec) * 1_000_000_000 + int(st.nanosec)
        out = ti.process(preset.decode(msg).features, stamp)
        if odom.pose_at(stamp)[0] is None or out.status["ego_velocity"] is None:
            continue
        tw = odom.twist_at(stamp)
        diff = np.asarray(out.status["ego_velocity"]) - sensor_velocity(e, tw[:3], tw[3:])
        errs.append(float(np.linalg.norm(diff[:2] if name in PLANAR else diff)))
    return {"bag": str(bag), "sensor": name, "scans_compared": len(errs),
            "ego_velocity_error_median": float(np.median(errs)) if errs else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="urban")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--radar", nargs="+", default=["default", "ti_iwr6843"])
    ap.add_argument("--bag", type=Path, nargs="*", default=[])
    ap.add_argument("--sensor")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    result = {"scenario": args.scenario, "frames": args.frames, "seed": args.seed,
              "presets": {p: measure_preset(args.scenario, args.frames, p, args.seed) for p in args.radar}}
    if args.bag:
        result["bags"] = [measure_bag(b, args.sensor) for b in args.bag]
    first = result["presets"][args.radar[0]]
    for key in ("dynamic_precision", "dynamic_recall", "ego_velocity_error_median"):
        result[key] = first[key]  # the headline figures: the first preset's
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        tmp = args.out.with_name(f".{args.out.name}.tmp-{os.getpid()}")
        tmp.write_text(text + "\n")
        tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
