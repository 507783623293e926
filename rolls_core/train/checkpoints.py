"""Training checkpoints: the model checkpoint of :mod:`rolls_core.checkpoint` plus the state
``--resume`` needs (AdamW state, counters, RNG states as tensors, metric history, config).
Everything is plain tensors / numbers / strings, so it loads with ``weights_only=True``."""
from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import nn

from ..config import to_dict
from ..errors import RollsError
from ..grid import GridSpec

FORMAT = "rolls-checkpoint"
VERSION = 1


def save_training_state(path: Path, *, model: nn.Module, cfg, grid: GridSpec, data: dict, metrics: dict,
                        step: int, epoch: int, optimizer: dict | None = None, batch_in_epoch: int = 0,
                        rng: dict | None = None, history: list | None = None) -> Path:
    """Save atomically (temp name, then rename). Without ``optimizer`` it is a weights-only
    model checkpoint (the per-epoch snapshots); with it, ``--resume`` can continue from it."""
    payload = {
        "format": FORMAT, "version": VERSION, "model": model.state_dict(),
        "model_config": to_dict(cfg.model), "grid": grid.to_dict(),
        "feature_names": ["x", "y", "z", "power", "doppler"], "objective": cfg.objective,
        "data": data, "metrics": dict(metrics), "step": step, "epoch": epoch,
        "train_config": to_dict(cfg),
    }
    if optimizer is not None:
        payload["training"] = {"optimizer": optimizer, "batch_in_epoch": batch_in_epoch, "rng": rng,
                               "history": history or []}
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _load(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise RollsError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 -- any unpickling failure means a corrupt or foreign file
        raise RollsError(f"{path}: not a readable rolls checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise RollsError(f"{path}: not a rolls checkpoint")
    if ckpt.get("version") != VERSION:
        raise RollsError(f"{path}: checkpoint format version {ckpt.get('version')}, this rolls reads {VERSION}")
    return ckpt


def load_training_state(path: Path) -> dict:
    """Everything ``--resume`` needs: ``model``, ``optimizer``, ``step``, ``epoch``,
    ``batch_in_epoch``, ``rng``, ``history``, ``train_config``."""
    ckpt = _load(path)
    if "training" not in ckpt:
        raise RollsError(f"{path}: a model-only checkpoint, it has no optimizer state to resume from")
    t = ckpt["training"]
    return {"model": ckpt["model"], "optimizer": t["optimizer"], "step": ckpt["step"], "epoch": ckpt["epoch"],
            "batch_in_epoch": t["batch_in_epoch"], "rng": t["rng"], "history": t["history"],
            "train_config": ckpt["train_config"]}


def init_weights(model: nn.Module, path: str | Path, grid: GridSpec) -> tuple[list[str], list[str]]:
    """Copy the weights of checkpoint ``path`` whose names and shapes match ``model``'s (stage 2
    from stage 1, a downstream head on a pre-trained backbone). Returns ``(missing, unused)``
    parameter names; ``RollsError`` for another grid or when nothing matches."""
    ckpt = _load(Path(path))
    if GridSpec.from_dict(ckpt["grid"]) != grid:
        raise RollsError(f"init_from: {path} was trained on grid {ckpt['grid']}, the data is on {grid.to_dict()}")
    own = model.state_dict()
    src = ckpt["model"]
    take = {k: v for k, v in src.items() if k in own and own[k].shape == v.shape}
    if not take:
        raise RollsError(f"init_from: no weight of {path} matches the model")
    model.load_state_dict(take, strict=False)
    return sorted(set(own) - set(take)), sorted(set(src) - set(take))
