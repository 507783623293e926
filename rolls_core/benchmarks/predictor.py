"""``rolls bench --suite predictor`` (the default suite): Predictor latency, fast vs naive.

Cases: 300, 1,000, 3,000 and 20,000 radar points, at the paper grid (128 x 128 x 15) and at
256 x 256 x 15 (the same 0.4 m voxels over twice the extent), each in fast and naive mode in
the same process. The model is the bundled default when it exists (its config at 256 x 256),
else a random-init model of the default ModelConfig: latency does not depend on the weights.
Threads: ``ROLLS_BENCH_THREADS`` (default 2, the target machine's core count). Each row also
has ``cpu_p50_ms``, the process CPU time per call (all threads): on a shared, loaded machine the
wall-clock figures include waiting for a core, the CPU time does not.

Top-level keys are the 1,000-point paper-grid case: ``p50_ms``, ``p99_ms``, ``naive_p50_ms``;
``cases`` holds every row; ``targets`` says which of the project's targets are met.

``bev_seg``: what the BEV segmentation head adds (paper grid, 1,000 points, fast mode): the
same backbone with and without the head of ``params/train_bev_seg.yaml`` (or the bundled
default's head), calls alternating so machine load hits both alike; ``delta_p50_ms`` (wall) and
``delta_cpu_p50_ms`` (process CPU time) against the target of +10 ms.

``backends``: the torch and onnxruntime backends (:mod:`rolls_core.export`) of the bundled
model (else a random-init one) at 1 thread, 1,000 points, full ``predict`` calls alternating:
``torch`` and ``onnxruntime`` each with p50 / p99 / CPU p50, and ``ratio_p50`` (onnxruntime over
torch); ``onnxruntime`` is ``{"skipped": reason}`` when the package is not installed.
"""
from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# On a loaded CPU (a shared machine, a robot running other nodes) libgomp's default spin-waiting
# makes every parallel region of a predict wait for a descheduled peer thread:
# measured p50 390 ms vs 35 ms with passive waiting at load 8 on 2 cores. libgomp reads this once,
# when torch loads, so it only takes effect if torch is not imported yet.
_TORCH_FIRST = "torch" in sys.modules
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

POINTS = (300, 1000, 3000, 20000)
TARGETS = {"p50_ms": 25.0, "p99_ms": 40.0, "speedup": 3.0, "delta_20000_ms": 5.0, "bev_seg_delta_ms": 10.0}


def _grids():
    from ..grid import GridSpec

    return {"128x128x15": GridSpec(),
            "256x256x15": GridSpec(x_range=(0.0, 102.4), y_range=(-51.2, 51.2), z_range=(-3.0, 3.0), voxel_size=0.4)}


def radar_like_points(grid, n: int, seed: int = 0) -> np.ndarray:
    """``[n, 5]`` float32 points spread like a forward radar's: uniform azimuth in +-56 deg,
    range uniform over the grid's x extent, z around the sensor height, power and doppler."""
    rng = np.random.default_rng(seed)
    az = np.radians(rng.uniform(-56.0, 56.0, n))
    r = rng.uniform(1.0, grid.x_range[1], n)
    z = rng.normal(-1.0, 1.0, n).clip(grid.z_range[0], grid.z_range[1] - 1e-3)
    return np.c_[r * np.cos(az), r * np.sin(az), z, rng.normal(12.0, 6.0, n), rng.normal(0.0, 3.0, n)].astype(np.float32)


def _checkpoints(tmp: Path) -> dict:
    """grid name -> (checkpoint path, what it is)."""
    import torch

    from ..checkpoint import DEFAULT_CHECKPOINT, load, save
    from ..model import ModelConfig, RollsNet

    out, cfg = {}, ModelConfig()
    if DEFAULT_CHECKPOINT.exists():
        default = load(DEFAULT_CHECKPOINT)
        cfg = default.model_config
    for name, grid in _grids().items():
        if DEFAULT_CHECKPOINT.exists() and default.grid == grid:
            out[name] = (DEFAULT_CHECKPOINT, default.model_id)
            continue
        torch.manual_seed(0)
        path = save(tmp / f"{name}.pt", RollsNet(cfg, grid).eval(), stage="bench", model_id=f"random-init-{name}")
        out[name] = (path, f"random-init-{name}")
    return out


def run(quick: bool) -> dict:
    from . import measure
    from ..inference import Predictor

    threads = int(os.environ.get("ROLLS_BENCH_THREADS", "2"))
    runs, naive_runs = (8, 3) if quick else (200, 25)
    rows, notes = [], []
    with tempfile.TemporaryDirectory(prefix="rolls-bench-") as tmp:
        ckpts = _checkpoints(Path(tmp))
        for gname, (path, model) in ckpts.items():
            preds = {m: Predictor.from_checkpoint(path, threads=threads, mode=m) for m in ("fast", "naive")}
            for n in POINTS:
                pts = radar_like_points(preds["fast"].grid, n, seed=n)
                for mode, pred in preds.items():
                    stages: list[dict] = []
                    cpu: list[float] = []

                    def call(pred=pred, pts=pts, stages=stages, cpu=cpu):
                        c0 = time.process_time()  # CPU time of this process: the work, not the waiting
                        stages.append(pred.predict(pts).timings)
                        cpu.append((time.process_time() - c0) * 1e3)

                    res = measure(call,
                                  runs=runs if mode == "fast" else naive_runs, warmup=3 if quick else 10,
                                  max_seconds=5.0 if quick else (40.0 if mode == "fast" else 15.0))
                    med = {k: float(np.median([s[k] for s in stages[-res["runs"]:]])) for k in stages[0]}
                    rows.append({"grid": gname, "points": n, "mode": mode, "p50_ms": res["p50_ms"],
                                 "p99_ms": res["p99_ms"], "cpu_p50_ms": float(np.median(cpu[-res["runs"]:])), "encode_ms": med["encode"], "backbone_ms": med["backbone"],
                                 "occupancy_ms": med["occupancy"], "obstacle_ms": med["obstacle"], "runs": res["runs"],
                                 "model": model})

    def pick(grid, n, mode):
        return next(r for r in rows if r["grid"] == grid and r["points"] == n and r["mode"] == mode)

    head, head_naive = pick("128x128x15", 1000, "fast"), pick("128x128x15", 1000, "naive")
    for g in ckpts:
        f, nv = pick(g, 1000, "fast"), pick(g, 1000, "naive")
        notes.append(f"{g}: fast {f['p50_ms']:.1f} ms vs naive {nv['p50_ms']:.1f} ms at 1000 points "
                     f"({nv['p50_ms'] / f['p50_ms']:.1f}x); 20000 points +{pick(g, 20000, 'fast')['p50_ms'] - f['p50_ms']:.1f} ms")
    result = {
        "p50_ms": head["p50_ms"], "p99_ms": head["p99_ms"], "naive_p50_ms": head_naive["p50_ms"],
        "naive_p99_ms": head_naive["p99_ms"], "speedup": head_naive["p50_ms"] / head["p50_ms"],
        "delta_20000_ms": pick("128x128x15", 20000, "fast")["p50_ms"] - head["p50_ms"],
        "threads": threads, "quick": quick, "model": head["model"], "cases": rows,
        "load_average": [round(v, 2) for v in os.getloadavg()],
        "omp_wait_policy": "default (torch loaded before this suite)" if _TORCH_FIRST else os.environ["OMP_WAIT_POLICY"],  # other work on the machine skews the figures
    }
    result["targets"] = {"p50_ms<=25": result["p50_ms"] <= TARGETS["p50_ms"],
                         "p99_ms<=40": result["p99_ms"] <= TARGETS["p99_ms"],
                         "fast>=3x_naive": result["speedup"] >= TARGETS["speedup"],
                         "20000pts<=+5ms": result["delta_20000_ms"] <= TARGETS["delta_20000_ms"]}
    with tempfile.TemporaryDirectory(prefix="rolls-bench-") as tmp:
        result["bev_seg"] = bev_seg_case(Path(tmp), threads, runs=max(runs, 40))  # a median needs a few dozen
    result["targets"]["bev_seg<=+10ms"] = result["bev_seg"]["delta_p50_ms"] <= TARGETS["bev_seg_delta_ms"]
    rows.append({"grid": "128x128x15", "points": 1000, "mode": "fast+bev_seg", "p50_ms": result["bev_seg"]["p50_ms"],
                 "p99_ms": result["bev_seg"]["p99_ms"], "cpu_p50_ms": result["bev_seg"]["cpu_p50_ms"],
                 "runs": result["bev_seg"]["runs"], "model": result["bev_seg"]["model"]})
    notes.append(f"bev_seg head: +{result['bev_seg']['delta_p50_ms']:.1f} ms p50 wall, "
                 f"+{result['bev_seg']['delta_cpu_p50_ms']:.1f} ms CPU over the same model without it")
    with tempfile.TemporaryDirectory(prefix="rolls-bench-") as tmp:
        result["backends"] = backends_case(Path(tmp), runs=max(runs, 40))
    b = result["backends"]
    for name in ("torch", "onnxruntime"):
        if "p50_ms" in b[name]:
            rows.append({"grid": "128x128x15", "points": 1000, "mode": f"fast, backend {name}, 1 thread",
                         "p50_ms": b[name]["p50_ms"], "p99_ms": b[name]["p99_ms"], "cpu_p50_ms": b[name]["cpu_p50_ms"],
                         "runs": b[name]["runs"], "model": b["model"]})
    notes.append(f"backends at 1 thread: torch p50 {b['torch']['p50_ms']:.1f} ms, onnxruntime "
                 + (f"p50 {b['onnxruntime']['p50_ms']:.1f} ms (x{b['ratio_p50']:.2f} of torch)"
                    if "p50_ms" in b["onnxruntime"] else b["onnxruntime"]["skipped"]))
    result["table"] = [{k: v for k, v in r.items() if k != "model"} for r in rows]
    result["notes"] = notes + [f"targets: {result['targets']}"]
    return result


def bev_seg_case(tmp: Path, threads: int, runs: int) -> dict:
    """The fast Predictor with and without the BEV segmentation head, calls alternating."""
    import torch

    from ..checkpoint import DEFAULT_CHECKPOINT, load, save
    from ..config import load_yaml
    from ..grid import GridSpec
    from ..inference import Predictor
    from ..model import ModelConfig
    from ..model.downstream import build_net

    grid, cfg = GridSpec(), ModelConfig()
    default = load(DEFAULT_CHECKPOINT) if DEFAULT_CHECKPOINT.exists() else None
    if default is not None and default.grid == grid and "bev_seg" in default.heads:
        seg, model = default.build_model(), default.model_id
    else:
        if default is not None:
            cfg = default.model_config
        yaml = Path(__file__).resolve().parents[2] / "params" / "train_bev_seg.yaml"
        head = load_yaml(yaml).get("objective_options", {}).get("head", {}) if yaml.exists() else {}
        torch.manual_seed(0)
        seg, model = build_net(cfg, grid, {"bev_seg": head}).eval(), "random-init-bev_seg"
    plain = seg.without_heads()
    preds = {name: Predictor.from_checkpoint(save(tmp / f"{name}.pt", net), threads=threads)
             for name, net in (("plain", plain), ("bev_seg", seg))}
    pts = radar_like_points(grid, 1000, seed=1000)
    wall: dict[str, list] = {n: [] for n in preds}
    cpu: dict[str, list] = {n: [] for n in preds}
    for i in range(10 + max(runs, 5)):
        for name in (("plain", "bev_seg") if i % 2 else ("bev_seg", "plain")):
            c0, t0 = time.process_time(), time.perf_counter()
            preds[name].predict(pts)
            if i >= 10:  # after warm-up
                wall[name].append((time.perf_counter() - t0) * 1e3)
                cpu[name].append((time.process_time() - c0) * 1e3)
    p50 = {n: float(np.median(v)) for n, v in wall.items()}
    cpu50 = {n: float(np.median(v)) for n, v in cpu.items()}
    return {"model": model, "runs": len(wall["plain"]), "plain_p50_ms": p50["plain"], "p50_ms": p50["bev_seg"],
            "p99_ms": float(np.percentile(wall["bev_seg"], 99)), "delta_p50_ms": p50["bev_seg"] - p50["plain"],
            "plain_cpu_p50_ms": cpu50["plain"], "cpu_p50_ms": cpu50["bev_seg"],
            "delta_cpu_p50_ms": cpu50["bev_seg"] - cpu50["plain"]}


def backends_case(tmp: Path, runs: int) -> dict:
    """The torch and onnxruntime Predictors of one model at 1 thread, ``predict`` calls alternating
    (the export goes to ``tmp``); torch's thread count is restored afterwards."""
    import torch

    from ..checkpoint import DEFAULT_CHECKPOINT, load, save
    from ..errors import RollsError
    from ..export import export_onnx
    from ..grid import GridSpec
    from ..inference import Predictor
    from ..model import ModelConfig, RollsNet

    before = torch.get_num_threads()
    if DEFAULT_CHECKPOINT.exists():
        ckpt = load(DEFAULT_CHECKPOINT)
    else:
        torch.manual_seed(0)
        ckpt = load(save(tmp / "random.pt", RollsNet(ModelConfig(), GridSpec()).eval(), stage="bench",
                         model_id="random-init-128x128x15"))
    out: dict = {"model": ckpt.model_id, "threads": 1, "points": 1000}
    preds = {"torch": Predictor(ckpt, threads=1)}
    try:
        preds["onnxruntime"] = Predictor(ckpt, threads=1, backend="onnxruntime",
                                         onnx_path=export_onnx(ckpt, tmp / "model.onnx"))
    except RollsError as exc:  # the optional package is missing: time torch alone
        out["onnxruntime"] = {"skipped": str(exc)}
    try:
        pts = radar_like_points(ckpt.grid, 1000, seed=1000)
        wall: dict[str, list] = {n: [] for n in preds}
        cpu: dict[str, list] = {n: [] for n in preds}
        order = list(preds)
        for i in range(10 + max(runs, 5)):
            for name in (order if i % 2 else order[::-1]):
                c0, t0 = time.process_time(), time.perf_counter()
                preds[name].predict(pts)
                if i >= 10:  # after warm-up
                    wall[name].append((time.perf_counter() - t0) * 1e3)
                    cpu[name].append((time.process_time() - c0) * 1e3)
    finally:
        torch.set_num_threads(before)
    for name in preds:
        out[name] = {"p50_ms": float(np.median(wall[name])), "p99_ms": float(np.percentile(wall[name], 99)),
                     "cpu_p50_ms": float(np.median(cpu[name])), "runs": len(wall[name])}
    if "onnxruntime" in preds:
        out["ratio_p50"] = out["onnxruntime"]["p50_ms"] / out["torch"]["p50_ms"]
    return out
