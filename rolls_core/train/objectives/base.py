"""The objective interface: what a stage trains and how it is scored.

The loop (:mod:`rolls_core.train.loop`) only calls :meth:`Objective.build_model`,
:meth:`Objective.param_groups`, :meth:`Objective.loss` and :meth:`Objective.val_sums` /
:meth:`Objective.val_metrics`.
"""
from __future__ import annotations

import torch
from torch import nn

from ...config import from_dict
from ...errors import RollsError
from ...grid import GridSpec


def model_inputs(batch: dict, input_key: str) -> tuple[torch.Tensor, torch.Tensor, int]:
    """``(points [P, 5], batch_idx [P], B)`` of the ``radar`` or ``lidar`` input of a batch."""
    try:
        return batch[f"{input_key}_points"], batch[f"{input_key}_batch_idx"], int(batch["queries"].shape[0])
    except KeyError as exc:
        raise RollsError(f"batch has no {exc.args[0]!r} (model.input_key is {input_key!r})") from exc


class Objective:
    """Base class. ``Options`` is the dataclass of ``objective_options`` (None: takes none)."""

    Options: type | None = None

    def __init__(self, cfg, grid: GridSpec, dist):
        self.cfg, self.grid, self.dist = cfg, grid, dist
        self.options = self.check_options(cfg.objective_options)

    @classmethod
    def check_options(cls, options: dict):
        """``objective_options`` as ``cls.Options`` (``RollsError`` on unknown keys / bad values)."""
        if cls.Options is None:
            if options:
                raise RollsError(f"objective_options: objective takes none, got {sorted(options)}")
            return None
        return from_dict(cls.Options, options, "objective_options")

    def build_model(self) -> nn.Module:
        raise NotImplementedError

    def param_groups(self, model: nn.Module) -> list[dict]:
        """Optimizer parameter groups; a group's ``lr_scale`` (default 1) multiplies the
        schedule's learning rate for its parameters (e.g. a smaller rate for a pre-trained backbone)."""
        return [{"params": list(model.parameters()), "lr_scale": 1.0}]

    def loss(self, model: nn.Module, batch: dict) -> dict[str, torch.Tensor]:
        """Training loss of one batch: ``{"loss": scalar to minimise, <term>: scalar, ...}``."""
        raise NotImplementedError

    def val_sums(self, model: nn.Module, batch: dict) -> dict[str, torch.Tensor]:
        """Sums over one validation batch; summed over batches and processes, then
        :meth:`val_metrics` turns them into figures, so the result does not depend on batching."""
        raise NotImplementedError

    def val_metrics(self, sums: dict[str, float]) -> dict[str, float]:
        raise NotImplementedError


