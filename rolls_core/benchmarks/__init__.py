"""``rolls bench``: benchmark suites (DESIGN.md section 9).

Benchmarks are commands, never timed unit tests. Each suite is a module
``rolls_core.benchmarks.<name>`` exposing ``run(quick: bool) -> dict`` (JSON-able results,
including a ``"table"`` list of row dicts) and is listed in :data:`SUITES` (or, above the core, in the ``rolls.bench_suites`` entry-point group). Timings use
:func:`measure`: warm-up, then median and p99 over many runs, with the thread count and
device recorded, and where a suite has a reference (naive) path it is timed in the same
process so the ratio is meaningful on a noisy machine.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import time
from typing import Callable

import numpy as np

# suite name -> module; "predictor" is the default suite of `rolls bench`.
SUITES: dict[str, str] = {
    "predictor": "rolls_core.benchmarks.predictor",
    "adapters": "rolls_core.benchmarks.adapters",
    "sim": "rolls_core.benchmarks.sim",
    "labels": "rolls_core.benchmarks.labels",
}
ENTRY_POINT_GROUP = "rolls.bench_suites"  # suites of the packages above the core: name = module


def suites() -> dict[str, str]:
    """:data:`SUITES` plus the ``rolls.bench_suites`` entry points (the node's suites): name -> module."""
    import importlib.metadata

    out = dict(SUITES)
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        out.setdefault(ep.name, ep.value)
    return out


def measure(fn: Callable[[], object], runs: int = 100, warmup: int = 10, max_seconds: float = 30.0) -> dict:
    """Time ``fn()``: ``warmup`` untimed calls, then up to ``runs`` timed calls (stopping early
    after ``max_seconds``). Returns ``{"p50_ms", "p99_ms", "mean_ms", "min_ms", "runs"}``."""
    for _ in range(warmup):
        fn()
    times = []
    t_end = time.perf_counter() + max_seconds
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
        if time.perf_counter() > t_end and len(times) >= 5:
            break
    a = np.asarray(times)
    return {"p50_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "mean_ms": float(a.mean()),
            "min_ms": float(a.min()), "runs": int(a.size)}


def environment() -> dict:
    """Thread count and device, recorded with every benchmark result."""
    env = {"machine": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version()}
    try:
        import torch

        env["torch"] = torch.__version__
        env["torch_threads"] = torch.get_num_threads()
        env["device"] = "cpu"
    except ImportError:
        pass
    return env


def format_table(rows: list[dict]) -> str:
    """Rows of dicts as a fixed-width text table (floats with 3 significant decimals)."""
    if not rows:
        return "(no rows)"
    cols = list(dict.fromkeys(k for r in rows for k in r))

    def fmt(v):
        return f"{v:.3f}" if isinstance(v, float) else str(v)

    width = {c: max(len(c), *(len(fmt(r.get(c, ""))) for r in rows)) for c in cols}
    lines = ["  ".join(c.ljust(width[c]) for c in cols), "  ".join("-" * width[c] for c in cols)]
    lines += ["  ".join(fmt(r.get(c, "")).ljust(width[c]) for c in cols) for r in rows]
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--suite", default="predictor", choices=sorted(suites()) + ["all"],
                        help="which benchmark to run (default: predictor)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    parser.add_argument("--quick", action="store_true", help="fewer runs (smoke test of the benchmark)")


def run(args: argparse.Namespace) -> int:
    table = suites()
    names = sorted(table) if args.suite == "all" else [args.suite]
    results = {}
    for name in names:
        module = importlib.import_module(table[name])
        res = module.run(quick=args.quick)
        res.setdefault("environment", environment())
        results[name] = res
        if not args.json:
            print(f"== {name} ==  ({json.dumps(res['environment'])})")
            print(format_table(res.get("table", [])))
            for line in res.get("notes", []):
                print(line)
            print()
    if args.json:
        out = results[names[0]] if len(names) == 1 else results
        print(json.dumps(out, indent=None, sort_keys=False))
    return 0
