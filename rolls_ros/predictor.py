"""The Predictor the node's parameters name (``checkpoint``, ``device``, ``threads``, ``backend``, ``precision``, ``obstacle.*``,
``legacy.grid_in_base.*``, ``height.source``):
how the node, ``rolls replay`` and the node benchmarks load the model."""
from __future__ import annotations

from typing import Any

from rolls_core.errors import RollsError

from .params import NodeConfig


def load_predictor(config: NodeConfig, backend: str | None = None) -> Any:
    """The ``rolls_core.inference.Predictor`` of ``config`` (empty checkpoint: the bundled default),
    on the device of :func:`resolve_device`, with ``backend`` (``torch`` | ``onnxruntime``; None: the
    config's ``backend`` parameter, else torch). Raises :class:`RollsError` for a missing or foreign
    checkpoint, or onnxruntime asked for without the package."""
    try:
        import torch

        from rolls_core.inference import Predictor
    except ImportError as exc:  # a broken install: say so in one line rather than a traceback
        raise RollsError(f"the inference module cannot be imported ({exc})") from exc
    return Predictor.from_checkpoint(config["checkpoint"] or None, device=resolve_device(config["device"], torch),
                                     threads=config["threads"], obstacle=config.obstacle,
                                     grid_in_base=config.grid_in_base, radar_mount=config.extrinsic,
                                     backend=backend or config.values.get("backend", "torch"),
                                     height_source=config.values.get("height.source", "occupancy"),
                                     precision=config.values.get("precision", "fp32"))


def resolve_device(device: str, torch: Any) -> str:
    """``auto`` -> ``cuda`` when a GPU is usable, else ``cpu``; ``cuda`` without one is an error
    (``torch``: the module, passed so that a test can stand in for it)."""
    has_cuda = bool(torch.cuda.is_available())
    if device == "auto":
        return "cuda" if has_cuda else "cpu"
    if device == "cuda" and not has_cuda:
        raise RollsError("parameter 'device': cuda requested but torch sees no CUDA device "
                         f"(torch {torch.__version__}); use cpu or auto")
    return device
