"""``rolls bench --suite node_bev_seg``: what the BEV segmentation head adds to the live node's
latency (arrival -> OccupancyGrid publish, the figure DESIGN.md targets).

The node benchmark (:mod:`rolls_ros.bench`: one process, DDS, 1,000-point clouds at 13 Hz) runs
alternately with the bundled default model and with the same model with its head removed (the
occupancy network is the same weights), ``pairs`` times each, so slow drifts of this shared
machine hit both alike. Reported: each run's p50 / p99, the medians per model, the increment of
the medians and the paired increments. The target: the head adds at most 10 ms to the p50.
Since the pipeline publishes the grid before it finishes the segmentation, what remains is the
fast loop's column gathering.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

TARGET_MS = 10.0


def run(quick: bool = False, pairs: int | None = None) -> dict:
    from rolls_core import checkpoint
    from rolls_core.benchmarks import environment

    from . import bench
    from .params import NodeConfig
    from .predictor import load_predictor

    pairs = pairs or (1 if quick else 4)
    ck = checkpoint.load(None)
    if "bev_seg" not in ck.heads:
        return {"table": [], "notes": [f"the default model {ck.model_id} has no BEV head: nothing to compare"],
                "environment": environment()}
    plain = ck.build_model().without_heads()
    runs: dict[str, list[tuple[float, float]]] = {"without head": [], "with head": []}
    with tempfile.TemporaryDirectory(prefix="rolls-bench-") as tmp:
        path = checkpoint.save(Path(tmp) / "plain.pt", plain, stage="stage1", inference=dict(ck.inference))
        for i in range(pairs):
            for name in (("without head", "with head") if i % 2 == 0 else ("with head", "without head")):
                # the node's default parameters (one thread), with or without the head
                pred = load_predictor(NodeConfig().replace({"checkpoint": str(path) if name == "without head" else "",
                                                            "threads": 1}))
                r = bench.run(quick=quick, predictor=pred)
                runs[name].append((r["p50_ms"], r["p99_ms"]))
    table = []
    for name, vals in runs.items():
        for k, (p50, p99) in enumerate(vals):
            table.append({"model": name, "run": k + 1, "p50_ms": p50, "p99_ms": p99})
    med = {n: float(np.median([a for a, _ in v])) for n, v in runs.items()}
    paired = [w[0] - o[0] for w, o in zip(runs["with head"], runs["without head"])]
    delta = med["with head"] - med["without head"]
    notes = [f"node p50 (arrival -> OccupancyGrid publish), median of {pairs} runs each: without head "
             f"{med['without head']:.1f} ms, with head {med['with head']:.1f} ms: +{delta:.1f} ms "
             f"(target <= +{TARGET_MS:g} ms: {'met' if delta <= TARGET_MS else 'MISSED'}); paired increments "
             + ", ".join(f"{d:+.1f}" for d in paired) + " ms"]
    env = environment()
    env.update({"model_id": str(ck.model_id), "threads": 1, "pairs": pairs})
    return {"table": table, "notes": notes, "environment": env, "p50_without_ms": med["without head"],
            "p50_with_ms": med["with head"], "delta_p50_ms": delta, "paired_delta_ms": paired,
            "targets": {"bev_seg<=+10ms": delta <= TARGET_MS}}
