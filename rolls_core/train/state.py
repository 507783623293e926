"""Training checkpoints: a :mod:`rolls_core.checkpoint` model checkpoint (weights, grid, model
config, training-data summary, validation metrics) whose ``extra`` holds what ``--resume``
needs: AdamW state, step counters, RNG states as tensors, the metric history and the config.
All plain tensors / numbers / strings, so it loads with ``weights_only=True``."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import torch
from torch import nn

from .. import checkpoint
from ..config import to_dict
from ..errors import RollsError
from ..grid import GridSpec


def save_training_state(path: Path, *, model: nn.Module, cfg, data: dict, metrics: dict, step: int, epoch: int,
                        world: int = 1, optimizer: dict | None = None, batch_in_epoch: int = 0,
                        rng: dict | None = None, history: list | None = None) -> Path:
    """Save atomically. Without ``optimizer`` it is a plain model checkpoint (the per-epoch
    snapshots); with it, ``--resume`` can continue from it."""
    training = {"objective": cfg.objective, "data": data, "step": step, "epochs": epoch,
                "batch_size": cfg.batch_size, "lr": cfg.optim.lr, "seed": cfg.seed, "processes": world,
                "init_from": cfg.init_from}
    temporal = cfg.data.temporal
    inference = {}
    if temporal.enabled or cfg.model.age_feature:  # the scans the node, replay and eval feed by default
        inference["temporal_k"] = int(temporal.k_max)
        training["temporal"] = {"k_max": int(temporal.k_max), "odom_dropout": float(temporal.odom_dropout),
                                "age_feature": bool(cfg.model.age_feature)}
    extra = {"train_config": to_dict(cfg)}
    if optimizer is not None:
        extra.update(optimizer=optimizer, step=step, epoch=epoch, batch_in_epoch=batch_in_epoch, rng=rng,
                     history=history or [])
    return checkpoint.save(path, model, stage=cfg.objective, training=training, metrics=metrics, inference=inference,
                           extra=extra)


def load_training_state(path: Path) -> dict:
    """Everything ``--resume`` needs: ``model`` (state dict), ``optimizer``, ``step``, ``epoch``,
    ``batch_in_epoch``, ``rng``, ``history``, ``train_config``."""
    ckpt = checkpoint.load(path)
    if "optimizer" not in ckpt.extra:
        raise RollsError(f"{path}: a model-only checkpoint, it has no optimizer state to resume from")
    return {"model": ckpt.state_dict, **{k: ckpt.extra[k] for k in (
        "optimizer", "step", "epoch", "batch_in_epoch", "rng", "history", "train_config")}}


AGE_INPUT = "encoder.point_mlp.0.weight"  # the first point layer: its last input column is the age


def init_weights(model: nn.Module, path: str | Path, grid: GridSpec,
                 log: Callable[[str], None] | None = None) -> tuple[list[str], list[str]]:
    """Copy the weights of checkpoint ``path`` whose names and shapes match ``model``'s (stage 2
    from stage 1, a downstream head on a pre-trained backbone). Returns ``(missing, unused)``
    weight names; ``RollsError`` for another grid or when nothing matches.

    One widening: a single-scan checkpoint into a model with ``age_feature`` copies the first
    point layer's columns and sets the new age column to zero, so the model starts out computing
    exactly what the checkpoint does (said on ``log``)."""
    src = checkpoint.load(path, expected_grid=grid).state_dict
    own = model.state_dict()
    take = {k: v for k, v in src.items() if k in own and own[k].shape == v.shape}
    w_src, w_own = src.get(AGE_INPUT), own.get(AGE_INPUT)
    if (w_src is not None and w_own is not None and w_own.shape[0] == w_src.shape[0]
            and w_own.shape[1] == w_src.shape[1] + 1):
        wide = torch.zeros_like(w_own)
        wide[:, :-1] = w_src
        take[AGE_INPUT] = wide
        if log is not None:
            log(f"init_from: {AGE_INPUT} widened from {w_src.shape[1]} to {w_own.shape[1]} inputs, the age column zero")
    if not take:
        raise RollsError(f"init_from: no weight of {path} matches the model")
    model.load_state_dict(take, strict=False)
    return sorted(set(own) - set(take)), sorted(set(src) - set(take))
