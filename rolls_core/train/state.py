"""Training checkpoints: a :mod:`rolls_core.checkpoint` model checkpoint (weights, grid, model
config, training-data summary, validation metrics) whose ``extra`` holds what ``--resume``
needs: AdamW state, step counters, RNG states as tensors, the metric history and the config.
All plain tensors / numbers / strings, so it loads with ``weights_only=True``."""
from __future__ import annotations

from pathlib import Path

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
    extra = {"train_config": to_dict(cfg)}
    if optimizer is not None:
        extra.update(optimizer=optimizer, step=step, epoch=epoch, batch_in_epoch=batch_in_epoch, rng=rng,
                     history=history or [])
    return checkpoint.save(path, model, stage=cfg.objective, training=training, metrics=metrics, extra=extra)


def load_training_state(path: Path) -> dict:
    """Everything ``--resume`` needs: ``model`` (state dict), ``optimizer``, ``step``, ``epoch``,
    ``batch_in_epoch``, ``rng``, ``history``, ``train_config``."""
    ckpt = checkpoint.load(path)
    if "optimizer" not in ckpt.extra:
        raise RollsError(f"{path}: a model-only checkpoint, it has no optimizer state to resume from")
    return {"model": ckpt.state_dict, **{k: ckpt.extra[k] for k in (
        "optimizer", "step", "epoch", "batch_in_epoch", "rng", "history", "train_config")}}


def init_weights(model: nn.Module, path: str | Path, grid: GridSpec) -> tuple[list[str], list[str]]:
    """Copy the weights of checkpoint ``path`` whose names and shapes match ``model``'s (stage 2
    from stage 1, a downstream head on a pre-trained backbone). Returns ``(missing, unused)``
    weight names; ``RollsError`` for another grid or when nothing matches."""
    src = checkpoint.load(path, expected_grid=grid).state_dict
    own = model.state_dict()
    take = {k: v for k, v in src.items() if k in own and own[k].shape == v.shape}
    if not take:
        raise RollsError(f"init_from: no weight of {path} matches the model")
    model.load_state_dict(take, strict=False)
    return sorted(set(own) - set(take)), sorted(set(src) - set(take))
