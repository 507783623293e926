"""``rolls export --onnx OUT.onnx [CHECKPOINT]`` and the Predictor's onnxruntime backend.

The exported graph is the dense inference path after the point scatter: the three per-plane
backbones, the height head, the dense occupancy head (the plane-projected first layer of
:mod:`rolls_core.model.heads`, exactly as the torch fast path computes it), the calibration, and
the BEV segmentation head when the checkpoint has one. The TPV encoder (point MLP, voxel max
pooling by ``scatter_reduce``, the sparse 1x1 compression) stays in torch before the graph: its
sizes depend on the number of points and of occupied cells, and it is a small share of a frame.

Graph inputs (float32, NCHW; the encoder planes of :mod:`rolls_core.model.encoder`):
``bev [1, C, X', Y']``, ``fv [1, C, Y', Z]``, ``sv [1, C, X', Z]`` with ``C = plane_channels``;
with the radar evidence term (``model.evidence_reach``) also ``evidence [X, Y, Z]``, its logit
offsets (:meth:`~rolls_core.model.net.RollsNet.evidence_volume`, computed in torch beside the
encoder: a scatter over the points, like it), added before the calibration.
Outputs: ``logits [X, Y, Z]`` (uncalibrated, the evidence included), ``occupancy [X, Y, Z]`` = sigmoid(logit / T + b),
``height [X, Y]`` (m, grid-frame z), and ``bev_seg [X, Y]`` uint8 class ids when the model has that head.

``metadata_props`` records ``model_id``, ``grid`` (GridSpec.to_dict as JSON), ``calibration``
(``{"temperature", "bias"}`` JSON), ``heads`` and ``rolls_export`` (this format's version); the
file is written atomically. The exporter is torch's TorchScript-based one (``dynamo=False``):
the graph has static shapes and no control flow, which it exports directly, while the dynamo
exporter needs the extra package onnxscript.

onnxruntime and onnx are optional (``pip install .[onnx]``; ``make setup`` installs them): asking
for the backend or an export without them raises :class:`RollsError` naming the package.
"""
from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .atomic import atomic_file
from .checkpoint import Checkpoint, load, weights_hash
from .errors import RollsError

BACKENDS = ("torch", "onnxruntime")
OPSET = 17
EXPORT_VERSION = 1  # bump when the graph's inputs, outputs or maths change: old cached files are then unused
INPUTS = ("bev", "fv", "sv")
EXTRA = "pip install 'rolls_ros[onnx]' (make setup installs it)"


def require(package: str, what: str):
    """Import the optional ``package`` (onnx, onnxruntime), or :class:`RollsError` saying ``what`` needs it."""
    import importlib

    try:
        return importlib.import_module(package)
    except ImportError as exc:
        raise RollsError(f"{what} needs the Python package {package!r}, which is not installed ({EXTRA})") from exc


class DenseGraph(nn.Module):
    """The exported part of an eval-mode model: encoder planes -> the outputs of
    the module docstring, for one frame. The dense occupancy is the fast path's algebra on the
    whole grid at once: hidden features ``[X, Z, H, Y]`` (y innermost), each later layer one
    batched ``[H_out, H] @ [H, Y]`` matmul."""

    def __init__(self, model: nn.Module, temperature: float, bias: float, chunk_voxels: int = 8192):
        super().__init__()
        self.model = model
        self.has_evidence = getattr(model, "evidence", None) is not None
        self.grid = model.grid
        self.calibration = (float(temperature), float(bias))
        heads = getattr(model, "heads", None)
        self.seg = heads["bev_seg"] if heads is not None and "bev_seg" in heads else None
        self.linears = [m for m in model.occ_head.rest if isinstance(m, nn.Linear)]
        X, Y, Z = self.grid.shape
        # X rows per slab, as the torch fast path: a slab's hidden features stay in cache (the
        # loop is unrolled in the graph; one whole-grid tensor ran 2x slower in onnxruntime)
        self.slab = max(1, min(X, chunk_voxels // (Y * Z)))

    def input_names(self) -> list[str]:
        return list(INPUTS) + (["evidence"] if self.has_evidence else [])

    def output_names(self) -> list[str]:
        return ["logits", "occupancy", "height"] + (["bev_seg"] if self.seg is not None else [])

    def forward(self, bev: torch.Tensor, fv: torch.Tensor, sv: torch.Tensor, evidence: torch.Tensor | None = None):
        m, head = self.model, self.model.occ_head
        planes = {"bev": m.backbones["bev"](bev), "fv": m.backbones["fv"](fv), "sv": m.backbones["sv"](sv)}
        height = m.height2(planes["bev"])[0] + float(self.grid.height_origin)  # above the origin -> grid z
        pb, pf, ps = head.project_planes(planes, self.grid.shape)  # [1, X, H, Y], [1, Z, H, Y], [1, X, Z, H]
        gate = head.dense_gate(planes, self.grid.shape)  # [1, X, H, Y] (fusion: gated) or None
        if gate is None:
            pb, pf, ps = pb[0], pf[0], (ps[0] + head.first.bias)[..., None]
        else:  # h = pb + bias + gate * (pf + ps), as the torch fast path
            gate, pb, pf, ps = gate[0], pb[0] + head.first.bias[:, None], pf[0], ps[0][..., None]
        X = pb.shape[0]
        st = self.seg.stride if self.seg is not None else 1
        pf_cols = pf[:, :, ::st]  # the BEV head reads every stride-th column in x and y
        slabs, bev = [], []
        for x0 in range(0, X, self.slab):
            x1 = min(X, x0 + self.slab)
            h = ps[x0:x1] + pf[None]  # [n, Z, H, Y] pre-activations, the fast path's order of operations
            if gate is not None:
                h = h * gate[x0:x1, None]
            h = h + pb[x0:x1, None]
            for layer in self.linears:
                h = torch.matmul(layer.weight, torch.relu(h)) + layer.bias[:, None]
            slabs.append(h[:, :, 0])  # [n, Z, Y]
            first = x0 + (-x0 % st)  # the slab's first row whose x index is a multiple of the stride
            if self.seg is not None and first < x1:
                # the same pre-activations of the head's columns only (cheaper than slicing the slab's),
                # their occupancy features pooled over z: [n', H, Y']
                rows = ps[first:x1:st] + pf_cols[None]
                if gate is not None:
                    rows = rows * gate[first:x1:st, None, :, ::st]
                feats = torch.relu(rows + pb[first:x1:st, None, :, ::st])
                bev.append(self.seg.pool(self.seg.normalize(feats[None]))[0][0])
        logits = torch.cat(slabs).permute(0, 2, 1)  # [X, Z, Y] -> [X, Y, Z]
        if evidence is not None:  # the radar evidence term, before the calibration as in the torch path
            logits = logits + evidence
        t, b = self.calibration
        calibrated = logits / t + b if (t, b) != (1.0, 0.0) else logits  # as the torch path: identity skips both
        out = [logits, torch.sigmoid(calibrated), height]
        if self.seg is not None:  # the pooled BEV feature map [1, H, X', Y'] through the U-Net
            out.append(self.seg.bev_classes(torch.cat(bev).permute(1, 0, 2)[None])[0])
        return tuple(out)


def plane_inputs(model: nn.Module) -> tuple[torch.Tensor, ...]:
    """Zero inputs of the graph's shapes (``bev``, ``fv``, ``sv``, and ``evidence`` for a model
    with that term), for tracing."""
    enc = model.encoder
    C = enc.compress["bev"].out_features
    planes = tuple(torch.zeros(1, C, *enc.plane_shapes[p]) for p in INPUTS)
    return planes + ((torch.zeros(model.grid.shape),) if getattr(model, "evidence", None) is not None else ())


def cache_key(ckpt: Checkpoint) -> str:
    """Short sha256 of everything the exported graph depends on: weights, grid, heads, calibration,
    opset and :data:`EXPORT_VERSION`."""
    record = {"weights": weights_hash(ckpt.state_dict), "grid": ckpt.grid.to_dict(),
              "heads": sorted(ckpt.heads), "calibration": list(ckpt.temperature_bias),
              "opset": OPSET, "export_version": EXPORT_VERSION}
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:12]


def metadata(ckpt: Checkpoint) -> dict[str, str]:
    """The ``metadata_props`` of an export of ``ckpt`` (module docstring)."""
    t, b = ckpt.temperature_bias
    return {"model_id": ckpt.model_id, "grid": json.dumps(ckpt.grid.to_dict(), sort_keys=True),
            "calibration": json.dumps({"temperature": t, "bias": b}), "heads": json.dumps(sorted(ckpt.heads)),
            "rolls_export": str(EXPORT_VERSION), "cache_key": cache_key(ckpt)}


def export_onnx(ckpt: Checkpoint, out: str | Path, opset: int = OPSET) -> Path:
    """Write the :class:`DenseGraph` of ``ckpt`` to ``out`` (atomically) with its metadata; returns ``out``."""
    onnx = require("onnx", "rolls export --onnx")
    # eval mode: the exporter folds each BatchNorm into its convolution, as the torch fast path does
    graph = DenseGraph(ckpt.build_model("cpu"), *ckpt.temperature_bias).eval()
    buf = io.BytesIO()
    with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
        # the tracer warns that shapes become constants: the graph is for this grid only, by design
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter's notice, chosen above
        torch.onnx.export(graph, plane_inputs(graph.model), buf, input_names=graph.input_names(),
                          output_names=graph.output_names(), opset_version=int(opset), dynamo=False,
                          do_constant_folding=True)
    proto = onnx.load_from_string(buf.getvalue())
    del proto.metadata_props[:]
    for k, v in metadata(ckpt).items():
        proto.metadata_props.add(key=k, value=v)
    proto.doc_string = f"rolls dense inference graph of {ckpt.model_id} (encoder planes -> occupancy)"
    out = Path(out)
    with atomic_file(out) as f:
        f.write(proto.SerializeToString())
    return out


def cache_dir() -> Path:
    """Where exports made on the fly are kept: ``$ROLLS_CACHE_DIR/onnx``, else
    ``$XDG_CACHE_HOME/rolls/onnx``, else ``~/.cache/rolls/onnx``."""
    if os.environ.get("ROLLS_CACHE_DIR"):
        return Path(os.environ["ROLLS_CACHE_DIR"]) / "onnx"
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "rolls" / "onnx"


def cached_export(ckpt: Checkpoint) -> Path:
    """The ONNX file of ``ckpt`` in :func:`cache_dir`, ``<model_id>-<cache_key>.onnx``, exported first if absent."""
    path = cache_dir() / f"{ckpt.model_id}-{cache_key(ckpt)}.onnx"
    if not path.exists():
        try:
            export_onnx(ckpt, path)
        except OSError as exc:
            raise RollsError(f"onnx cache {path.parent}: cannot write the export ({exc.strerror or exc}); "
                             "set ROLLS_CACHE_DIR or pass onnx_path") from exc
    return path


class OnnxBackend:
    """An onnxruntime session of the :class:`DenseGraph` of ``ckpt`` on the CPU, ``threads`` intra-op
    threads. ``path``: an exported file (its ``model_id``, ``grid`` and ``calibration`` must match
    ``ckpt``); None: :func:`cached_export`."""

    def __init__(self, ckpt: Checkpoint, threads: int, path: str | Path | None = None):
        ort = require("onnxruntime", "backend 'onnxruntime'")
        path = Path(path) if path is not None else cached_export(ckpt)
        if not path.is_file():
            raise RollsError(f"onnx file {path}: not found")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # no spin-waiting: on a loaded CPU a spinning pool thread waits for a descheduled peer
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own untyped errors for a bad file
            raise RollsError(f"onnx file {path}: onnxruntime cannot load it ({str(exc).splitlines()[0]})") from exc
        meta = self.session.get_modelmeta().custom_metadata_map
        want = metadata(ckpt)
        for key in ("model_id", "grid", "calibration", "heads", "rolls_export"):
            if meta.get(key) != want[key]:
                raise RollsError(f"onnx file {path}: {key} is {meta.get(key)!r}, the checkpoint's is {want[key]!r} "
                                 "(export it again: rolls export --onnx)")
        self.path = path
        self.outputs = [o.name for o in self.session.get_outputs()]
        # the model_id (a hash of the weights) matched, so the file has the input when the model has the term
        self.has_evidence = "evidence" in {i.name for i in self.session.get_inputs()}

    def run(self, planes: dict[str, torch.Tensor], evidence: torch.Tensor | None = None) -> dict[str, np.ndarray]:
        """Encoder planes (``{"bev", "fv", "sv"}`` ``[1, C, H, W]``, any memory format), and for a model
        with the radar evidence term its ``evidence [X, Y, Z]`` -> output name -> array."""
        feeds = {p: planes[p].detach().cpu().contiguous().numpy() for p in INPUTS}
        if self.has_evidence:
            if evidence is None:
                raise RollsError(f"onnx file {self.path}: the graph needs the radar evidence volume")
            feeds["evidence"] = evidence.detach().cpu().contiguous().numpy()
        return dict(zip(self.outputs, self.session.run(self.outputs, feeds)))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", nargs="?", default=None,
                        help="checkpoint (.pt); default: the bundled rolls_core/weights/default.pt")
    parser.add_argument("--onnx", required=True, metavar="OUT.onnx", help="the ONNX file to write")
    parser.add_argument("--opset", type=int, default=OPSET, help=f"ONNX opset (default {OPSET})")


def run(args: argparse.Namespace) -> int:
    ckpt = load(args.checkpoint)
    out = export_onnx(ckpt, args.onnx, opset=args.opset)
    t, b = ckpt.temperature_bias
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): {ckpt.model_id}, grid {'x'.join(map(str, ckpt.grid.shape))}, "
          f"calibration T={t:g} b={b:g}, heads {', '.join(sorted(ckpt.heads)) or 'none'}")
    return 0
