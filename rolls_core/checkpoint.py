"""Versioned, safe checkpoints and the model card (``rolls info CKPT``).

A checkpoint is one ``torch.save`` file holding only tensors and plain Python types (dict,
list, tuple, str, int, float, bool, None), so it loads with ``torch.load(weights_only=True)``
and can never run code. Layout (format version 1)::

    format          "rolls-checkpoint"
    format_version  1
    model_id        e.g. "stage1-3f2a9c41d0be" (stage + hash of the weights unless given)
    stage           "stage1" | "teacher" | "stage2" | ...
    created         ISO 8601 UTC time of saving
    rolls_version   rolls_core.__version__ that wrote it
    grid            GridSpec.to_dict() (a record without ``ground_aligned`` loads as the legacy
                    sensor frame, see GridSpec.from_dict)
    model_config    ModelConfig as a dict
    feature_order   ["x", "y", "z", "power", "doppler"] (msg_adapters.FEATURE_NAMES)
    training        summary of the training data and run (bags, frames, epochs, ...)
    metrics         validation figures (name -> number or mapping)
    inference       defaults for the Predictor (fov, radar_pose, obstacle band)
    state_dict      the RollsNet weights
    heads           optional: downstream heads, task -> DownstreamConfig as a dict (e.g.
                    {"bev_seg": {...}}); with heads the model is a RollsDownstreamNet
                    (rolls_core.model.downstream) whose head weights are ``heads.<task>.*``
    extra           anything else the trainer needs (optimizer state, RNG states, ...)
    calibration     optional: {"temperature": T, "bias": b, "fitted_on": {...}}; the Predictor
                    publishes p = sigmoid(logit / T + b) (``rolls calibrate``); absent: T = 1, b = 0

Saving is atomic (:func:`rolls_core.atomic.atomic_file`: a temp file in the same folder, then a rename); every way a file can
be wrong (missing, truncated, another project's pickle, a plain state_dict, a newer format,
another grid) raises :class:`~rolls_core.errors.RollsError` naming the file and the problem.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

FORMAT = "rolls-checkpoint"
FORMAT_VERSION = 1
SUPPORTED_VERSIONS = (1,)
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_CHECKPOINT = WEIGHTS_DIR / "default.pt"
_PLAIN = (str, int, float, bool, type(None))


def _check_plain(value: Any, where: str) -> None:
    """Refuse (at save time, with the key path) anything ``weights_only`` loading would reject."""
    import torch

    if isinstance(value, (torch.Tensor, *_PLAIN)):
        return
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, (str, int)):
                raise _error(where, f"key {k!r} is a {type(k).__name__}; use str or int keys")
            _check_plain(v, f"{where}.{k}")
        return
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_plain(v, f"{where}[{i}]")
        return
    raise _error(where, f"is a {type(value).__module__}.{type(value).__name__}; a checkpoint holds only tensors "
                        "and plain Python types (convert arrays to tensors or lists)")


def _error(where: str, msg: str):
    from .errors import RollsError

    return RollsError(f"checkpoint: {where} {msg}")


def weights_hash(state_dict: dict) -> str:
    """Short sha256 of the weights (names, dtypes, shapes and bytes), stable across saves."""
    import torch

    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:12]


@dataclass
class Checkpoint:
    """A loaded checkpoint. ``build_model()`` returns the RollsNet with its weights, in eval mode."""

    path: Path | None
    format_version: int
    model_id: str
    stage: str
    created: str
    rolls_version: str
    grid: Any  # GridSpec
    model_config: Any  # ModelConfig
    feature_order: tuple[str, ...]
    state_dict: dict
    training: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    inference: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)
    heads: dict = field(default_factory=dict)  # task -> DownstreamConfig
    calibration: dict = field(default_factory=dict)  # {"temperature", "bias", "fitted_on"}, or {} (identity)

    @property
    def temperature_bias(self) -> tuple[float, float]:
        """``(T, b)`` of the published ``p = sigmoid(logit / T + b)``; ``(1.0, 0.0)`` when uncalibrated."""
        c = self.calibration
        return (float(c["temperature"]), float(c["bias"])) if c else (1.0, 0.0)

    @property
    def num_parameters(self) -> int:
        return int(sum(t.numel() for k, t in self.state_dict.items()
                       if t.dtype.is_floating_point and not k.endswith(("running_mean", "running_var"))))

    @property
    def input_range(self) -> dict | None:
        """The radar input range of the training data (``rolls_core.sensors.input_range``:
        power on the model's scale and points per scan, p5 / p50 / p95), or None when not recorded."""
        data = self.training.get("data")
        found = data.get("input_range") if isinstance(data, dict) else None
        return found if isinstance(found, dict) and "power_db" in found and "points_per_scan" in found else None

    @property
    def size_bytes(self) -> int | None:
        return self.path.stat().st_size if self.path is not None and self.path.exists() else None

    def build_model(self, device: str = "cpu"):
        """The :class:`~rolls_core.model.RollsNet` of this checkpoint with its weights, eval mode
        (a :class:`~rolls_core.model.downstream.RollsDownstreamNet` when it has heads)."""
        from .errors import RollsError
        from .model.downstream import build_net

        model = build_net(self.model_config, self.grid, self.heads)
        try:
            model.load_state_dict(self.state_dict, strict=True)
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()
            why = first[0] if first else exc
            raise RollsError(f"{self.path}: weights do not fit the model config ({why})") from exc
        return model.to(device).eval()

    def summary(self) -> dict:
        """Everything but the tensors, as JSON-able data."""
        from .config import to_dict

        return {"path": str(self.path) if self.path else None, "model_id": self.model_id, "stage": self.stage,
                "format_version": self.format_version, "created": self.created, "rolls_version": self.rolls_version,
                "grid": self.grid.to_dict(), "grid_shape": list(self.grid.shape),
                "model_config": to_dict(self.model_config),
                "feature_order": list(self.feature_order), "num_parameters": self.num_parameters,
                "heads": {t: to_dict(c) for t, c in self.heads.items()},
                "size_bytes": self.size_bytes, "training": _jsonable(self.training), "metrics": _jsonable(self.metrics),
                "input_range": _jsonable(self.input_range),
                "inference": _jsonable(self.inference), "calibration": _jsonable(self.calibration)}


def _jsonable(v: Any) -> Any:
    import torch

    if isinstance(v, torch.Tensor):
        return v.tolist() if v.numel() <= 16 else f"<tensor {tuple(v.shape)} {v.dtype}>"
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    return v


def save(path: str | Path, model, *, stage: str = "stage1", training: dict | None = None,
         metrics: dict | None = None, inference: dict | None = None, extra: dict | None = None,
         model_id: str | None = None) -> Path:
    """Write ``model`` (a RollsNet, or a DDP wrapper of one) to ``path`` atomically; returns the path.

    ``training``, ``metrics``, ``inference`` and ``extra`` must hold only tensors and plain
    Python types (checked here, with the offending key path in the error)."""
    import torch

    from . import __version__
    from .atomic import atomic_file
    from .config import to_dict
    from msg_adapters import FEATURE_NAMES

    net = getattr(model, "module", model)  # unwrap DistributedDataParallel
    state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
    payload = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "model_id": model_id or f"{stage}-{weights_hash(state)}", "stage": str(stage),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "rolls_version": __version__, "grid": net.grid.to_dict(), "model_config": to_dict(net.cfg),
        "feature_order": list(FEATURE_NAMES), "training": dict(training or {}), "metrics": dict(metrics or {}),
        "inference": dict(inference or {}), "state_dict": state, "extra": dict(extra or {}),
        "heads": {t: to_dict(c) for t, c in getattr(net, "head_configs", dict)().items()},
    }
    for key in ("training", "metrics", "inference", "extra", "grid", "model_config", "heads"):
        _check_plain(payload[key], key)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path, "wb", fsync=True) as fh:
        torch.save(payload, fh)
    return path


def check_calibration(record: Any, where: str) -> dict:
    """``record`` as a calibration dict (see the module docstring); RollsError naming ``where``
    for anything else (a temperature that is not a positive finite number, a non-finite bias)."""
    import math

    from .errors import RollsError

    if not isinstance(record, dict) or "temperature" not in record or "bias" not in record:
        raise RollsError(f"{where}: calibration must be a mapping with temperature and bias, got {record!r}")
    t, b = record["temperature"], record["bias"]
    if not (isinstance(t, (int, float)) and isinstance(b, (int, float)) and math.isfinite(t) and t > 0
            and math.isfinite(b)):
        raise RollsError(f"{where}: calibration needs a positive finite temperature and a finite bias, got {t!r}, {b!r}")
    return dict(record)


def with_calibration(src: str | Path, record: dict, out: str | Path) -> Path:
    """Write checkpoint ``src`` again as ``out`` (may be ``src``), atomically, with its
    ``calibration`` replaced by ``record``; everything else is kept as stored."""
    import torch

    from .atomic import atomic_file

    load(src)  # refuses anything that is not a readable rolls checkpoint
    payload = torch.load(src, map_location="cpu", weights_only=True)
    payload["calibration"] = check_calibration(record, str(out))
    _check_plain(payload["calibration"], "calibration")
    with atomic_file(out, "wb", fsync=True) as fh:
        torch.save(payload, fh)
    return Path(out)


def load(path: str | Path | None, expected_grid=None, map_location: str = "cpu") -> Checkpoint:
    """Read and validate a checkpoint (``None``: the bundled default model).

    ``expected_grid``: a GridSpec the caller needs; a checkpoint trained for another grid is
    refused. Raises RollsError for a missing, corrupt, foreign or incompatible file."""
    import pickle
    import zipfile

    import torch

    from .config import from_dict
    from .errors import RollsError
    from .grid import GridSpec
    from .model import ModelConfig
    from msg_adapters import FEATURE_NAMES

    if path is None:
        path = DEFAULT_CHECKPOINT
        if not path.exists():
            raise RollsError(f"no bundled default model: {path} does not exist (train one with `make train-default`, "
                             "or pass a checkpoint path)")
    path = Path(path)
    if not path.is_file():
        raise RollsError(f"{path}: checkpoint not found" if not path.exists() else f"{path}: not a file")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; anything else is not ours
        raise RollsError(f"{path}: not a readable checkpoint (not a torch zip archive: corrupt, truncated "
                         "or another kind of file)")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
        raise RollsError(f"{path}: refusing to load: holds objects other than tensors and plain types "
                         f"({found.group(1) if found else 'unknown object'}); not a rolls checkpoint") from exc
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile, KeyError, TypeError) as exc:
        raise RollsError(f"{path}: not a readable checkpoint (corrupt or truncated): "
                         f"{(str(exc).splitlines() or [type(exc).__name__])[0][:200]}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        what = "a plain state_dict or another project's file" if isinstance(payload, dict) else type(payload).__name__
        raise RollsError(f"{path}: not a rolls checkpoint (no format tag {FORMAT!r}; looks like {what})")
    version = payload.get("format_version")
    if version not in SUPPORTED_VERSIONS:
        raise RollsError(f"{path}: checkpoint format version {version!r} is not supported by this rolls "
                         f"(it reads version {', '.join(map(str, SUPPORTED_VERSIONS))}); re-export it or upgrade rolls")
    missing = [k for k in ("model_id", "grid", "model_config", "feature_order", "state_dict") if k not in payload]
    if missing:
        raise RollsError(f"{path}: incomplete rolls checkpoint, missing {missing}")
    try:
        grid = GridSpec.from_dict(payload["grid"])
    except RollsError as exc:
        raise RollsError(f"{path}: bad grid in checkpoint: {exc}") from exc
    model_config = from_dict(ModelConfig, payload["model_config"], f"{path}: model_config")
    if tuple(payload["feature_order"]) != tuple(FEATURE_NAMES):
        raise RollsError(f"{path}: point feature order {list(payload['feature_order'])} differs from this rolls' "
                         f"{list(FEATURE_NAMES)}")
    if expected_grid is not None and grid != expected_grid:
        raise RollsError(f"{path}: the model was trained for grid {grid.to_dict()} (shape {grid.shape}) "
                         f"but grid {expected_grid.to_dict()} (shape {expected_grid.shape}) is configured")
    from .model.downstream import TASKS, DownstreamConfig

    heads = payload.get("heads") or {}
    if not isinstance(heads, dict) or set(heads) - set(TASKS):
        raise RollsError(f"{path}: heads must map tasks {list(TASKS)} to configs, got {heads!r}")
    heads = {t: from_dict(DownstreamConfig, c, f"{path}: heads.{t}") for t, c in heads.items()}
    state = payload["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise RollsError(f"{path}: state_dict is not a mapping of tensors")
    return Checkpoint(path=path, format_version=int(version), model_id=str(payload["model_id"]),
                      stage=str(payload.get("stage", "")), created=str(payload.get("created", "")),
                      rolls_version=str(payload.get("rolls_version", "")), grid=grid, model_config=model_config,
                      feature_order=tuple(payload["feature_order"]), state_dict=state,
                      training=payload.get("training") or {}, metrics=payload.get("metrics") or {},
                      inference=payload.get("inference") or {}, extra=payload.get("extra") or {}, heads=heads,
                      calibration=(check_calibration(payload["calibration"], str(path))
                                   if payload.get("calibration") is not None else {}))


# ---- the model card ---------------------------------------------------------------------------
def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def _bullets(d: dict, indent: int = 0) -> list[str]:
    lines = []
    for k, v in _jsonable(d).items():
        pad = "  " * indent
        if isinstance(v, dict) and v:
            lines.append(f"{pad}- {k}:")
            lines += _bullets(v, indent + 1)
        else:
            lines.append(f"{pad}- {k}: {_fmt(v)}")
    return lines


def model_card_markdown(ckpt: Checkpoint) -> str:
    """The model card of a checkpoint as Markdown (printed by ``rolls info``; shipped next to
    the bundled weights as ``default.md``)."""
    from .config import to_dict

    g = ckpt.grid
    X, Y, Z = g.shape
    size = ckpt.size_bytes
    lines = [f"# Model card: {ckpt.model_id}", "",
             f"- stage: {ckpt.stage}", f"- format version: {ckpt.format_version}",
             f"- created: {ckpt.created} (rolls {ckpt.rolls_version})",
             f"- parameters: {ckpt.num_parameters:,}" + (f"; file {size / 1e6:.2f} MB" if size else ""),
             f"- input: {ckpt.model_config.input_key} points, features {', '.join(ckpt.feature_order)}",
             "- heads: occupancy, height" + "".join(f", {t} ({c.num_classes} classes)" for t, c in ckpt.heads.items()),
             "",
             "## Grid", "",
             f"- frame: {g.frame_description}",
             f"- x {_fmt(list(g.x_range))} m, y {_fmt(list(g.y_range))} m, z {_fmt(list(g.z_range))} m, "
             f"voxel {_fmt(list(g.voxel_size))} m",
             f"- shape X x Y x Z = {X} x {Y} x {Z} ({g.num_voxels:,} voxels)", "",
             "## Model config", ""]
    lines += _bullets(to_dict(ckpt.model_config))
    lines += ["", "## Training data", ""]
    data = ckpt.training.get("data")
    training = ({**ckpt.training, "data": {k: v for k, v in data.items() if k != "input_range"}}
                if isinstance(data, dict) else ckpt.training)  # the input range has its own section
    lines += _bullets(training) if training else ["(not recorded)"]
    lines += ["", "## Radar input range (training data)", ""] + _input_range_lines(ckpt.input_range)
    lines += ["", "## Validation metrics", ""]
    if ckpt.metrics:
        flat = {k: v for k, v in _jsonable(ckpt.metrics).items() if not isinstance(v, (dict, list))}
        nested = {k: v for k, v in ckpt.metrics.items() if k not in flat}
        if flat:
            lines += ["| metric | value |", "|---|---|"] + [f"| {k} | {_fmt(v)} |" for k, v in flat.items()]
        if nested:
            lines += [""] + _bullets(nested)
    else:
        lines.append("(none recorded)")
    if ckpt.inference:
        lines += ["", "## Inference defaults", ""] + _bullets(ckpt.inference)
    lines += ["", "## Calibration", ""] + _calibration_lines(ckpt.calibration)
    return "\n".join(lines) + "\n"


def _calibration_lines(record: dict) -> list[str]:
    if not record:
        return ["(none: published p = sigmoid(logit); fit one with `rolls calibrate`)"]
    t, b = float(record["temperature"]), float(record["bias"])
    lines = [f"- published p = sigmoid(logit / {_fmt(t)} + {_fmt(b)})"]
    fitted = record.get("fitted_on")
    return lines + (_bullets({"fitted_on": fitted}) if isinstance(fitted, dict) and fitted else [])


def _input_range_lines(record: dict | None) -> list[str]:
    if record is None:
        return ["(not recorded; the node compares clouds with the simulator's typical range, "
                "see docs/readme/node.md)"]
    power, points = record["power_db"], record["points_per_scan"]
    return [f"- power on the model's scale (dB): p5 {_fmt(float(power[0]))}, p50 {_fmt(float(power[1]))}, "
            f"p95 {_fmt(float(power[2]))}",
            f"- points per scan inside the grid: p5 {_fmt(float(points[0]))}, p50 {_fmt(float(points[1]))}, "
            f"p95 {_fmt(float(points[2]))}" + (f" (over {record['scans']} scans)" if "scans" in record else "")]


# ---- `rolls info` -------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", nargs="?", default=None,
                        help="checkpoint file (default: the bundled model rolls_core/weights/default.pt)")
    parser.add_argument("--json", action="store_true", help="print the metadata as one JSON object")


def run(args: argparse.Namespace) -> int:
    ckpt = load(args.checkpoint)
    if args.json:
        print(json.dumps(ckpt.summary(), indent=2))
    else:
        print(model_card_markdown(ckpt), end="")
    return 0
