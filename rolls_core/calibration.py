"""Probability calibration (``rolls calibrate``): a temperature T and a bias b, so that the
published occupancy ``p = sigmoid(logit / T + b)`` means what it says (Nav2 reads p x 100
against fixed thresholds; balanced occupied/free training samples inflate p).

Fitted by minimising the BCE over the observed voxels of validation frames (a label cache),
scored like the evaluation (:mod:`rolls_core.eval.navigation`): occupied = voxels holding a
LiDAR return, free = voxels a LiDAR ray crossed before its return (the cache's ``ray_labels``
when it has them, else :func:`rolls_core.labels.rays.ray_voxel_labels` of the frame's LiDAR),
only inside the radar's field of view (:func:`rolls_core.inference.visible_cells` at the
bag's radar pose, ``T_grid_radar`` of the cache manifest, with the checkpoint's ``fov``).
The record is stored in the checkpoint (``calibration``, see :mod:`rolls_core.checkpoint`);
the :class:`~rolls_core.inference.Predictor` applies it to every probability it publishes.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from .errors import RollsError

HELP = "fit a temperature and bias that calibrate a checkpoint's occupancy on validation frames"


def observed_labels(frame: dict, grid, rng: np.random.Generator) -> np.ndarray:
    """``[X, Y, Z]`` uint8 ray labels of a cache frame (``RAY_FREE`` / ``RAY_OCC`` / ``RAY_UNKNOWN``
    of :mod:`rolls_core.labels.rays`): the cached ``ray_labels``, else computed from its LiDAR."""
    if "ray_labels" in frame:
        return np.asarray(frame["ray_labels"], np.uint8)
    from .labels.rays import ground_flags, ray_voxel_labels

    lidar = np.asarray(frame["lidar"])
    return ray_voxel_labels(lidar, frame["lidar_origin"], grid, rng, ground=ground_flags(lidar, grid))


def fit_temperature_bias(logits: np.ndarray, occupied: np.ndarray) -> tuple[float, float]:
    """``(T, b)`` minimising the mean BCE of ``sigmoid(logits / T + b)`` against ``occupied``.

    Args:
        logits: ``[N]`` uncalibrated occupancy logits.
        occupied: ``[N]`` bool truth.
    Two parameters, (log T, b), by L-BFGS in float64 from the identity (T = 1, b = 0).
    """
    import torch
    import torch.nn.functional as F

    y = np.asarray(occupied, bool).reshape(-1)
    n_occ = int(y.sum())
    if n_occ == 0 or n_occ == y.size:
        raise RollsError(f"calibrate: need both occupied and free observed voxels, got {n_occ} occupied of {y.size}")
    lt = torch.from_numpy(np.asarray(logits, np.float64).reshape(-1))
    yt = torch.from_numpy(y.astype(np.float64))
    params = torch.zeros(2, dtype=torch.float64, requires_grad=True)  # log T, b
    opt = torch.optim.LBFGS([params], lr=1.0, max_iter=200, tolerance_grad=1e-12, tolerance_change=1e-14,
                            line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = F.binary_cross_entropy_with_logits(lt * torch.exp(-params[0]) + params[1], yt)
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
    log_t, b = params.detach().tolist()
    if not (math.isfinite(log_t) and math.isfinite(b)):
        raise RollsError("calibrate: the fit diverged (non-finite temperature or bias)")
    return math.exp(log_t), b


def calibrated(logits: np.ndarray, temperature: float, bias: float) -> np.ndarray:
    """``sigmoid(logits / T + b)`` as float64 (what the Predictor publishes, up to float32 rounding)."""
    z = np.asarray(logits, np.float64) / temperature + bias
    return 0.5 * (1.0 + np.tanh(0.5 * z))  # the logistic function without overflow warnings


def bce(p: np.ndarray, occupied: np.ndarray) -> float:
    """Mean binary cross-entropy (nats) of probabilities ``p [N]`` against ``occupied [N]``."""
    p = np.clip(np.asarray(p, np.float64), 1e-12, 1 - 1e-12)
    y = np.asarray(occupied, bool)
    return float(-np.mean(np.where(y, np.log(p), np.log1p(-p))))


def _frames(caches: list[Path], grid, max_frames: int):
    """The (cache, shard entry, local index, T_grid_radar or None) of up to ``max_frames``
    frames spread evenly over ``caches``, refusing a cache built on another grid."""
    from .data.dataset import load_manifest
    from .grid import GridSpec

    rows = []
    for cache in caches:
        manifest = load_manifest(cache)
        if GridSpec.from_dict(manifest["grid"]) != grid:
            raise RollsError(f"{cache}: cache grid {manifest['grid']} differs from the checkpoint's {grid.to_dict()}")
        pose = {b.get("stem"): b.get("extrinsic", {}).get("T_grid_radar") for b in manifest.get("bags", [])}
        for entry in manifest["shards"]:
            rows += [(cache, entry, i, pose.get(entry.get("bag"))) for i in range(entry["frames"])]
    if not rows:
        raise RollsError(f"calibrate: no frames in {[str(c) for c in caches]}")
    pick = np.unique(np.linspace(0, len(rows) - 1, min(max_frames, len(rows))).round().astype(np.int64))
    return [rows[i] for i in pick]


def collect(predictor, caches: list[Path], max_frames: int = 200, seed: int = 0, progress: bool = True
            ) -> tuple[np.ndarray, np.ndarray, int]:
    """Uncalibrated logits ``[N]`` float32 and truth ``[N]`` bool of the observed voxels inside the
    field of view of up to ``max_frames`` cache frames, and the number of frames read."""
    from tqdm import tqdm

    from .data.shards import ShardReader
    from .geometry import to_xyz_rpy
    from .labels.rays import RAY_OCC, RAY_UNKNOWN

    grid = predictor.grid
    frames = _frames([Path(c) for c in caches], grid, max_frames)
    readers: dict[Path, ShardReader] = {}
    logits, truth = [], []
    for k, (cache, entry, i, t_grid_radar) in enumerate(tqdm(frames, desc="rolls calibrate", unit="frame",
                                                             disable=not progress, file=sys.stderr)):
        shard = Path(cache) / "shards" / entry["name"]
        if shard not in readers:
            readers[shard] = ShardReader(shard)
        frame = readers[shard].frame(i)
        if t_grid_radar is not None:
            predictor.set_radar_pose_in_grid(*to_xyz_rpy(np.asarray(t_grid_radar, np.float64)))
        elif predictor.radar_pose is None:
            raise RollsError(f"{cache}: bag {entry.get('bag')} records no radar pose (extrinsic.T_grid_radar) "
                             "and the checkpoint gives none; rebuild the cache with `rolls labels`")
        labels = observed_labels(frame, grid, np.random.default_rng([seed, k]))
        seen = (labels != RAY_UNKNOWN) & predictor.visible[:, :, None]
        logits.append(predictor.logits(frame["radar"])[seen])
        truth.append(labels[seen] == RAY_OCC)
    return np.concatenate(logits), np.concatenate(truth), len(frames)


def fit_checkpoint(checkpoint: str | Path | None, caches: list[str | Path], max_frames: int = 200,
                   progress: bool = True, device: str = "cpu") -> dict:
    """The calibration record of ``checkpoint`` fitted on ``caches`` (module docstring):
    ``{"temperature", "bias", "fitted_on": {"caches", "frames", "voxels", "occupied_share",
    "ece_before", "ece_after", "bce_before", "bce_after"}}``; "before" is the checkpoint's
    current calibration (identity when it has none)."""
    from .checkpoint import load
    from .eval.navigation import expected_calibration_error
    from .inference import Predictor

    if max_frames < 1:
        raise RollsError(f"calibrate: --max-frames must be >= 1, got {max_frames}")
    ckpt = load(checkpoint)
    predictor = Predictor(ckpt, device=device, mode="fast")
    logits, occ, n_frames = collect(predictor, [Path(c) for c in caches], max_frames, progress=progress)
    t, b = fit_temperature_bias(logits, occ)
    before, after = calibrated(logits, *ckpt.temperature_bias), calibrated(logits, t, b)
    return {"temperature": t, "bias": b, "fitted_on": {
        "caches": [str(c) for c in caches], "frames": int(n_frames), "voxels": int(occ.size),
        "occupied_share": float(occ.mean()),
        "ece_before": expected_calibration_error(before, occ), "ece_after": expected_calibration_error(after, occ),
        "bce_before": bce(before, occ), "bce_after": bce(after, occ)}}


# ---- `rolls calibrate` ----------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="checkpoint to calibrate")
    parser.add_argument("--cache", action="append", required=True,
                        help="validation label cache (`rolls labels --out`), repeatable; frames never trained on")
    parser.add_argument("--out", default=None, help="calibrated checkpoint to write (default: replace --checkpoint)")
    parser.add_argument("--max-frames", type=int, default=200, help="frames used, spread evenly over the caches")
    parser.add_argument("--device", default="cpu", help="torch device of the model (default cpu)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from .checkpoint import with_calibration

    record = fit_checkpoint(args.checkpoint, args.cache, args.max_frames, progress=not args.no_progress,
                            device=args.device)
    out = with_calibration(args.checkpoint, record, args.out or args.checkpoint)
    f = record["fitted_on"]
    print(f"rolls calibrate: T = {record['temperature']:.4g}, b = {record['bias']:.4g} on {f['voxels']:,} observed "
          f"voxels of {f['frames']} frames (occupied {f['occupied_share']:.1%}); ECE {f['ece_before']:.4f} -> "
          f"{f['ece_after']:.4f}; wrote {out}")
    return 0
