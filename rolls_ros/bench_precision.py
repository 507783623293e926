"""``rolls bench --suite node_precision``: the live node's latency (arrival -> OccupancyGrid
publish, :mod:`rolls_ros.bench`: one process, DDS, 1,000-point clouds at 13 Hz, one thread, the
bundled model) with the plane backbones in fp32 and in bf16 (the ``precision`` parameter,
:mod:`rolls_core.inference`).

The node benchmark runs alternately with the two predictors, ``pairs`` times each, in one
process, so slow drifts of this shared machine hit both alike. Reported: each run's p50 / p99,
the medians per precision, their ratio, the node's p50 target (25 ms) for each, whether this
CPU has native bfloat16 units, and on the benchmark's cloud how many visible cells of the
published grid change Nav2 class (free < 25, 25..64, occupied >= 65) between the two.
"""
from __future__ import annotations

import numpy as np

TARGET_MS = 25.0
PRECISIONS = ("fp32", "bf16")


def nav2_class(grid: np.ndarray) -> np.ndarray:
    """Nav2's reading of an int8 grid: -1 unknown, 0 free (< 25), 1 in between, 2 occupied (>= 65)."""
    from rolls_core.eval.navigation import NAV2_FREE, NAV2_OCCUPIED

    g = np.asarray(grid)
    return np.where(g < 0, -1, np.where(g >= NAV2_OCCUPIED, 2, np.where(g < NAV2_FREE, 0, 1)))


def run(quick: bool = False, pairs: int | None = None) -> dict:
    from rolls_core.benchmarks import environment
    from rolls_core.inference import native_bf16

    from . import bench
    from .params import NodeConfig
    from .predictor import load_predictor

    pairs = pairs or (1 if quick else 3)
    predictors = {p: load_predictor(NodeConfig.from_values({"precision": p})) for p in PRECISIONS}
    runs: dict[str, list[tuple[float, float]]] = {p: [] for p in PRECISIONS}
    for i in range(pairs):
        for p in (PRECISIONS if i % 2 == 0 else PRECISIONS[::-1]):
            r = bench.run(quick=quick, predictor=predictors[p])
            runs[p].append((r["p50_ms"], r["p99_ms"]))
    table = [{"precision": p, "run": j + 1, "p50_ms": p50, "p99_ms": p99}
             for p, vals in runs.items() for j, (p50, p99) in enumerate(vals)]
    med = {p: float(np.median([a for a, _ in v])) for p, v in runs.items()}
    cloud = bench.radar_cloud()
    cloud = np.stack([cloud[f] for f in ("x", "y", "z", "power", "doppler")], axis=1)
    grids = {p: pred.predict(pred.to_grid(cloud), bev_seg=False).obstacle_grid for p, pred in predictors.items()}
    visible = grids["fp32"] >= 0
    changed = float((nav2_class(grids["fp32"]) != nav2_class(grids["bf16"]))[visible].mean()) if visible.any() else 0.0
    native = native_bf16()
    notes = [f"node p50 (arrival -> OccupancyGrid publish), median of {pairs} runs each: fp32 {med['fp32']:.1f} ms, "
             f"bf16 {med['bf16']:.1f} ms (fp32 / bf16 = {med['fp32'] / med['bf16']:.2f}); target p50 <= "
             f"{TARGET_MS:g} ms: fp32 {'met' if med['fp32'] <= TARGET_MS else 'MISSED'}, bf16 "
             f"{'met' if med['bf16'] <= TARGET_MS else 'MISSED'}; this CPU "
             f"{'has' if native else 'has no'} native bfloat16 units (precision auto = "
             f"{'bf16' if native else 'fp32'})",
             f"the benchmark cloud's grid: {100 * changed:.2f} % of the visible cells change Nav2 class in bf16"]
    env = environment()
    env.update({"model_id": str(predictors["fp32"].model_id), "threads": 1, "pairs": pairs, "native_bf16": native})
    return {"table": table, "notes": notes, "environment": env, "p50_fp32_ms": med["fp32"], "p50_bf16_ms": med["bf16"],
            "speedup": med["fp32"] / med["bf16"], "class_changed": changed,
            "targets": {f"fp32<={TARGET_MS:g}ms": med["fp32"] <= TARGET_MS, f"bf16<={TARGET_MS:g}ms": med["bf16"] <= TARGET_MS}}
