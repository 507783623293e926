"""``rolls bench --suite node``: end-to-end latency of the live node through DDS, in one process.

One process holds the real :class:`~rolls_ros.occupancy_node.OccupancyNode` (default model,
default parameters) and a client node that publishes a 1,000-point radar cloud (sensor-data
QoS) at the radar's nominal 13 Hz and waits for its OccupancyGrid before the next is due (so no
cloud is dropped and every sample is one cloud's latency). Reported, p50 / p99 over the runs
after warm-up:

* ``node: arrival -> OccupancyGrid publish``: from the subscription callback receiving the
  cloud to ``publish()`` of its grid returning (the node's own clock, the figure DESIGN.md
  targets: p50 <= 30 ms, p99 <= 45 ms);
* ``node: outside predictor``: that minus ``Predictor.predict`` of the same cloud (decode,
  transform, message building, hand-over to the worker, publish; target <= 3 ms);
* ``client round trip``: publish -> grid received by the client (adds DDS both ways);
* ``predictor.predict direct``: the reference path, the same cloud straight into the
  Predictor in this process, so the node's overhead is a same-machine ratio.
"""
from __future__ import annotations

import os
import random
import threading
import time
from typing import Any

import numpy as np

from rolls_core.benchmarks import environment, measure

POINTS = 1000
RATE_HZ = 13.0  # the radar's nominal rate (the simulator's): clouds arrive as on a robot
TARGETS = {"p50_ms": 30.0, "p99_ms": 45.0, "outside_p50_ms": 3.0}


EGO_SPEED = 5.0  # m/s forward: the clouds' Doppler is a still scene's seen from a moving radar


def radar_cloud(n: int = POINTS, seed: int = 0) -> np.ndarray:
    """``[n]`` structured x y z power doppler (float32, radar frame): returns spread over the
    radar's +-56 deg field of view at 2..60 m, the shape of a real 4D radar scan; Doppler of a
    still scene with the radar at :data:`EGO_SPEED` forward (0.1 m/s noise), so the temporal
    input's Doppler fit holds."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(2.0, 60.0, n)
    az = np.radians(rng.uniform(-56.0, 56.0, n))
    el = np.radians(rng.uniform(-7.5, 7.5, n))
    pts = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("power", "<f4"), ("doppler", "<f4")])
    pts["x"], pts["y"], pts["z"] = r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)
    pts["power"] = rng.uniform(10.0, 40.0, n)
    pts["doppler"] = -EGO_SPEED * np.cos(el) * np.cos(az) + rng.normal(0.0, 0.1, n)
    return pts


def run(quick: bool = False, predictor: Any = None, parameters: dict | None = None) -> dict:
    """The node benchmark; ``parameters``: node parameter overrides (e.g. ``{"temporal.k": 5}``)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data
    from msg_adapters import numpy_to_pointcloud2, pointcloud2_to_features, rclpy_classes
    from nav_msgs.msg import OccupancyGrid
    from sensor_msgs.msg import PointCloud2

    from .occupancy_node import GRID_QOS, OccupancyNode
    from .params import NodeConfig
    from .predictor import load_predictor
    from .topics import OCCUPANCY_TOPIC

    runs, warmup = (30, 5) if quick else (300, 20)
    predictor = predictor if predictor is not None else load_predictor(NodeConfig())
    classes = rclpy_classes()
    cloud = numpy_to_pointcloud2(radar_cloud(), classes.header("radar", (1, 0)), classes=classes)

    # A private DDS domain: a demo or test running beside the benchmark must not feed it.
    domain = int(os.environ.get("ROLLS_BENCH_DOMAIN", random.randint(100, 200)))
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    from rclpy.parameter import Parameter

    node = OccupancyNode(predictor=predictor, context=context,
                         parameter_overrides=[Parameter(k, value=v) for k, v in (parameters or {}).items()])
    client = rclpy.create_node("rolls_bench_client", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(client)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    got = threading.Event()
    received: list[float] = []

    def on_grid(_msg) -> None:
        received.append(time.perf_counter())
        got.set()

    client.create_subscription(OccupancyGrid, OCCUPANCY_TOPIC, on_grid, GRID_QOS)
    pub = client.create_publisher(PointCloud2, "/radar/points", qos_profile_sensor_data)
    try:
        deadline = time.monotonic() + 10.0
        while (pub.get_subscription_count() == 0 or client.count_publishers(OCCUPANCY_TOPIC) == 0) \
                and time.monotonic() < deadline:
            time.sleep(0.05)
        round_trip = []
        period = 1.0 / RATE_HZ
        next_due = time.perf_counter()
        for i in range(warmup + runs):
            time.sleep(max(0.0, next_due - time.perf_counter()))
            next_due += period
            got.clear()
            stamp = 1_000_000_000 + round(i * 1e9 / RATE_HZ)  # the radar's rate: older scans within temporal.max_age
            cloud.header.stamp.sec, cloud.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
            t0 = time.perf_counter()
            pub.publish(cloud)
            if not got.wait(5.0):  # best effort QoS may lose one: send again
                continue
            if i >= warmup:
                round_trip.append((received[-1] - t0) * 1e3)
        stats = node.pipeline.stats
        lat = np.asarray(stats.latency_ms)[warmup:]
        outside = np.asarray(stats.outside_ms)[warmup:]
        predict_in_node = np.asarray(stats.predict_ms)[warmup:]
        wait = np.asarray(stats.wait_ms)[warmup:]
        snap = stats.snapshot()
    finally:
        executor.shutdown()
        node.destroy_node()
        client.destroy_node()
        rclpy.try_shutdown(context=context)

    # The reference path: the same cloud, already in the grid frame, straight into predict(), on a
    # fresh thread like the node's worker (the main thread's torch/OpenMP state differs).
    # Twice: back to back (warm caches) and at the radar's rate like the node (idle gaps between
    # calls: on this machine one call then takes ~1.3x as long), so the node's own overhead is
    # the difference to the second. bev_seg=False as the node calls it: a BEV head finishes after the grid.
    points = predictor.to_grid(pointcloud2_to_features(cloud).features)
    box: dict = {}

    def paced() -> None:
        times, due = [], time.perf_counter()
        for i in range(warmup + max(20, runs // 3)):
            time.sleep(max(0.0, due - time.perf_counter()))
            due += period
            t = time.perf_counter()
            predictor.predict(points, bev_seg=False)
            times.append((time.perf_counter() - t) * 1e3)
        box["paced"] = np.asarray(times[warmup:])

    ref = threading.Thread(target=lambda: (box.update(
        direct=measure(lambda: predictor.predict(points, bev_seg=False), runs=max(20, runs // 3), warmup=5)),
        paced()))
    ref.start()
    ref.join()
    direct = box["direct"]

    def row(name: str, a: np.ndarray) -> dict:
        return {"path": name, "p50_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)),
                "runs": int(a.size)}

    table = [row("node: arrival -> OccupancyGrid publish", lat),
             row("node: outside predictor", outside),
             row("node: queue wait (arrival -> worker)", wait),
             row("node: predictor.predict inside node", predict_in_node),
             row("client round trip (pub -> grid received)", np.asarray(round_trip)),
             {"path": "predictor.predict direct, back to back (reference)", "p50_ms": direct["p50_ms"],
              "p99_ms": direct["p99_ms"], "runs": direct["runs"]},
             row(f"predictor.predict direct, paced at {RATE_HZ:g} Hz (reference)", box["paced"])]
    p50, p99, out50 = table[0]["p50_ms"], table[0]["p99_ms"], table[1]["p50_ms"]
    env = environment()
    env.update({"device": str(getattr(predictor, "device", "cpu")), "points": POINTS,
                "model_id": str(predictor.model_id), "ros_domain_id": domain})
    notes = [f"targets: p50 <= {TARGETS['p50_ms']:g} ms ({'met' if p50 <= TARGETS['p50_ms'] else 'MISSED'}), "
             f"p99 <= {TARGETS['p99_ms']:g} ms ({'met' if p99 <= TARGETS['p99_ms'] else 'MISSED'}), "
             f"outside predictor p50 <= {TARGETS['outside_p50_ms']:g} ms "
             f"({'met' if out50 <= TARGETS['outside_p50_ms'] else 'MISSED'})",
             f"node p50 / direct predict p50 = {p50 / direct['p50_ms']:.2f} back to back, "
             f"{p50 / table[-1]['p50_ms']:.2f} paced at {RATE_HZ:g} Hz; dropped {snap.get('clouds_dropped', 0)}, "
             f"errors {snap['errors_total']}"]
    return {"table": table, "notes": notes, "environment": env,
            "p50_ms": p50, "p99_ms": p99, "outside_p50_ms": out50, "targets": TARGETS}
