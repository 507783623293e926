"""``rolls bench --suite node_temporal``: what K-scan input adds to the live node's latency
(arrival -> OccupancyGrid publish, :mod:`rolls_ros.bench`: one process, DDS, 1,000-point clouds at
13 Hz whose Doppler is a still scene seen from a radar moving at 5 m/s, no odometry: the Doppler
path, the dearer one).

The node benchmark runs alternately with ``temporal.k`` 1 and 5, ``pairs`` times each, in one
process, so slow drifts of this shared machine hit both alike. Reported: each run's p50 / p99,
the medians per K and their difference. The target: K = 5 adds at most 3 ms to the p50.
"""
from __future__ import annotations

import numpy as np

TARGET_MS = 3.0
K = 5


def run(quick: bool = False, pairs: int | None = None) -> dict:
    from rolls_core.benchmarks import environment

    from . import bench
    from .params import NodeConfig
    from .predictor import load_predictor

    pairs = pairs or (1 if quick else 3)
    predictor = load_predictor(NodeConfig())
    runs: dict[int, list[tuple[float, float]]] = {1: [], K: []}
    for i in range(pairs):
        for k in ((1, K) if i % 2 == 0 else (K, 1)):
            r = bench.run(quick=quick, predictor=predictor, parameters={"temporal.k": k})
            runs[k].append((r["p50_ms"], r["p99_ms"]))
    table = [{"temporal.k": k, "run": j + 1, "p50_ms": p50, "p99_ms": p99}
             for k, vals in runs.items() for j, (p50, p99) in enumerate(vals)]
    med = {k: float(np.median([a for a, _ in v])) for k, v in runs.items()}
    delta = med[K] - med[1]
    paired = [a[0] - b[0] for a, b in zip(runs[K], runs[1])]
    notes = [f"node p50 (arrival -> OccupancyGrid publish), median of {pairs} runs each: K=1 {med[1]:.1f} ms, "
             f"K={K} {med[K]:.1f} ms: {delta:+.1f} ms (target <= +{TARGET_MS:g} ms: "
             f"{'met' if delta <= TARGET_MS else 'MISSED'}); paired differences "
             + ", ".join(f"{d:+.1f}" for d in paired) + " ms"]
    env = environment()
    env.update({"model_id": str(predictor.model_id), "threads": 1, "pairs": pairs, "k": K})
    return {"table": table, "notes": notes, "environment": env, "p50_k1_ms": med[1], f"p50_k{K}_ms": med[K],
            "delta_p50_ms": delta, "paired_delta_ms": paired, "targets": {f"k{K}<=+{TARGET_MS:g}ms": delta <= TARGET_MS}}
