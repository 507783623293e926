"""Objectives of the LiDAR teacher, stage 2, and the ALSO / UnO baselines.

* ``teacher``  (:class:`Teacher`): the stage-1 network and losses with LiDAR input
  (``model.input_key: lidar``). The height terms average over the cells the LiDAR input
  covers (``height_valid``): for a LiDAR-input model the paper's mask M (cells with input
  points) is exactly that; nothing of the radar is read.
* ``stage2``   (:class:`Stage2`): a stage-1 radar model (``init_from``) fine-tuned so its
  occupancy agrees with a frozen teacher's, stage-1 losses kept with the config's weights.
* ``also``     (:class:`Also`): ALSO-style: BCE on the occupancy queries (around LiDAR surface
  points) with the generic voxel network (:mod:`rolls_core.model.voxel_net`).
* ``uno``      (:class:`Uno`): UnO-style: BCE on samples along the LiDAR rays (free before the
  return, occupied just behind it; :mod:`rolls_core.labels.rays`), same voxel network.

``also`` / ``uno`` read radar or LiDAR input by ``model.input_key`` (also_r / also_l, ...).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ...errors import RollsError
from ...labels.rays import RayConfig, ray_samples
from ...model.voxel_net import VoxelNetConfig, VoxelOccNet
from .base import Objective, model_inputs
from .stage1 import Stage1


def _kl_to_teacher(student_logits: torch.Tensor, teacher_logits: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    """Bernoulli KL(p_t || p_s) per point from logits: ``BCE(s, p_t) - H(p_t)``. The BCE with the
    teacher's probability as a soft target has the same gradient; subtracting the target's
    entropy (= ``BCE(t, p_t)``) makes the logged value 0 when the two agree."""
    p_t = torch.sigmoid(teacher_logits)
    kl = (F.binary_cross_entropy_with_logits(student_logits, p_t, reduction="none")
          - F.binary_cross_entropy_with_logits(teacher_logits, p_t, reduction="none"))
    return kl.mean() if reduction == "mean" else kl.sum()


def _query_sums(logits: torch.Tensor, labels: torch.Tensor) -> dict[str, torch.Tensor]:
    """Validation sums of binary occupancy logits ``[B, Q]`` against 0/1 ``labels [B, Q]``."""
    lab = labels > 0.5
    pred = logits > 0
    return {"queries": torch.tensor(float(lab.numel())),
            "bce": F.binary_cross_entropy_with_logits(logits, lab.to(logits.dtype), reduction="sum"),
            "tp": (pred & lab).sum(), "fp": (pred & ~lab).sum(), "fn": (~pred & lab).sum(),
            "correct": (pred == lab).sum()}


def _query_metrics(s: dict[str, float]) -> dict[str, float]:
    q = max(s["queries"], 1.0)
    return {"occ": s["bce"] / q, "query_acc": s["correct"] / q,
            "occ_iou": s["tp"] / max(s["tp"] + s["fp"] + s["fn"], 1.0)}


class Teacher(Stage1):
    """Stage 1 on LiDAR input alone (module docstring); validation figures as :class:`Stage1`,
    with the height errors over ``height_valid``."""

    def build_model(self) -> nn.Module:
        if self.cfg.model.input_key != "lidar":
            raise RollsError(f"objective teacher needs model.input_key: lidar, got {self.cfg.model.input_key!r}")
        return super().build_model()

    def height_mask(self, batch: dict) -> torch.Tensor:
        # the LiDAR model's M is its own input's cells: nothing of the radar is read
        return batch["height_valid"]


@dataclass
class Stage2Options:
    """``objective_options`` of ``stage2``.

    Attributes:
        teacher: checkpoint of the LiDAR teacher (``objective: teacher``), same grid.
        query_weight: weight of the agreement at the occupancy queries.
        voxel_weight: weight of the agreement at ``voxel_samples`` voxel centres per frame.
        voxel_samples: voxel centres drawn uniformly (with replacement) per frame and step.
    """

    teacher: str = ""
    query_weight: float = 1.0
    voxel_weight: float = 1.0
    voxel_samples: int = 16384

    def validate(self) -> None:
        if not self.teacher:
            raise RollsError("stage2 needs objective_options.teacher: the LiDAR teacher checkpoint")
        if self.query_weight < 0 or self.voxel_weight < 0 or self.voxel_samples < 0:
            raise RollsError("stage2: query_weight, voxel_weight and voxel_samples must be >= 0")


class Stage2(Stage1):
    """The paper's stage 2: the radar model is fine-tuned to agree with the LiDAR teacher.

    Loss: ``w1 L_h1 + w2 L_h2 + w3 L_occ`` (stage 1, on the radar input, weights from ``loss``)
    ``+ query_weight KL_q + voxel_weight KL_v``, where ``KL = KL(p_teacher || p_student)`` of the
    Bernoulli occupancy, averaged over

    * ``KL_q``: the frame's occupancy queries (where the LiDAR labels are), and
    * ``KL_v``: ``voxel_samples`` voxel centres drawn uniformly over the whole grid per frame.

    The teacher sees the frame's LiDAR scan and is frozen (eval mode, no gradient). Why both:
    at the queries the teacher's soft probabilities refine the hard 0/1 labels near surfaces;
    the voxel centres are where the evaluation reads the occupancy (rendering interpolates
    between them) and cover space no LiDAR query reaches (behind walls, above objects, far
    out, around radar ghosts and clutter), so occupancy the radar model invents there, which
    stage 1 never penalised, is pulled to the teacher's (mostly free) answer.

    Validation adds ``teacher_kl`` (mean KL over every voxel centre), ``teacher_mae`` (mean
    |p_s - p_t|) and ``teacher_iou`` (IoU of voxels >= 0.5 of student vs teacher).
    """

    Options = Stage2Options

    def __init__(self, cfg, grid, dist):
        super().__init__(cfg, grid, dist)
        from ...checkpoint import load

        try:
            ckpt = load(self.options.teacher, expected_grid=grid)
        except RollsError as exc:
            raise RollsError(f"objective_options.teacher: {exc}") from exc
        if ckpt.model_config.input_key != "lidar":
            raise RollsError(f"objective_options.teacher: {self.options.teacher} is a "
                             f"{ckpt.model_config.input_key}-input model (stage {ckpt.stage!r}); stage 2 needs "
                             "the LiDAR teacher (objective: teacher)")
        self.teacher = ckpt.build_model(str(dist.device))
        for p in self.teacher.parameters():
            p.requires_grad_(False)

    def build_model(self) -> nn.Module:
        if self.cfg.model.input_key != "radar":
            raise RollsError(f"objective stage2 fine-tunes a radar model: model.input_key must be radar, "
                             f"got {self.cfg.model.input_key!r}")
        return super().build_model()

    def voxel_samples(self, B: int, device) -> torch.Tensor:
        """``[B, G, 3]`` random voxel centres (global torch RNG: seeded per epoch by the loop)."""
        X, Y, Z = self.grid.shape
        n = self.options.voxel_samples
        flat = torch.randint(0, X * Y * Z, (B, n))
        idx = torch.stack([flat // (Y * Z), (flat // Z) % Y, flat % Z], dim=-1).double()
        lower = torch.tensor(self.grid.lower, dtype=torch.float64)
        voxel = torch.tensor(self.grid.voxel, dtype=torch.float64)
        return (lower + (idx + 0.5) * voxel).float().to(device)

    def forward(self, model: nn.Module, batch: dict, rays: bool = True) -> dict:
        """Student on the radar input at the queries and the voxel samples (and, with ray
        supervision, this step's ray samples); the teacher on the LiDAR input at the queries and
        voxel samples. ``occ_logits`` keeps only the queries (stage-1 loss)."""
        points, bidx, B = model_inputs(batch, "radar")
        queries = batch["queries"]
        Q = queries.shape[1]
        at = torch.cat([queries, self.voxel_samples(B, queries.device)], dim=1) if self.options.voxel_samples else queries
        extra = self.ray_targets(batch) if rays and self.rays else None
        student_at = at if extra is None else torch.cat([at, extra[0].to(at.device)], 1)
        out = self.split_rays(model(points, bidx, B, student_at), at.shape[1], extra)
        with torch.no_grad():
            lp, lidx, _ = model_inputs(batch, "lidar")
            teacher = self.teacher(lp, lidx, B, at)["occ_logits"]
        logits = out["occ_logits"]
        out = {**out, "occ_logits": logits[:, :Q], "agree_query": _kl_to_teacher(logits[:, :Q], teacher[:, :Q])}
        out["agree_voxel"] = _kl_to_teacher(logits[:, Q:], teacher[:, Q:]) if at.shape[1] > Q else logits.new_zeros(())
        return out

    def loss_weights(self) -> dict[str, float]:
        o = self.options
        return {**super().loss_weights(), "agree_query": o.query_weight, "agree_voxel": o.voxel_weight}

    def terms(self, out: dict, batch: dict) -> dict[str, torch.Tensor]:
        return {**super().terms(out, batch), "agree_query": out["agree_query"], "agree_voxel": out["agree_voxel"]}

    @torch.no_grad()
    def val_sums(self, model: nn.Module, batch: dict) -> dict[str, torch.Tensor]:
        sums = super().val_sums(model, batch)
        net = getattr(model, "module", model)
        points, bidx, B = model_inputs(batch, "radar")
        lp, lidx, _ = model_inputs(batch, "lidar")
        s = net.dense_logits(net.encode(points, bidx, B)["planes"])
        t = self.teacher.dense_logits(self.teacher.encode(lp, lidx, B)["planes"])
        ps, pt = torch.sigmoid(s), torch.sigmoid(t)
        a, b = ps >= 0.5, pt >= 0.5
        return {**sums, "voxels": torch.tensor(float(s.numel())), "kl_voxel": _kl_to_teacher(s, t, "sum"),
                "abs_voxel": (ps - pt).abs().sum(), "t_tp": (a & b).sum(), "t_union": (a | b).sum()}

    def val_metrics(self, s: dict[str, float]) -> dict[str, float]:
        out = super().val_metrics(s)
        n = max(s["voxels"], 1.0)
        out.update(teacher_kl=s["kl_voxel"] / n, teacher_mae=s["abs_voxel"] / n,
                   teacher_iou=s["t_tp"] / max(s["t_union"], 1.0))
        return out


@dataclass
class AlsoOptions:
    """``objective_options`` of ``also``: the voxel network's sizes."""

    network: VoxelNetConfig = field(default_factory=VoxelNetConfig)


@dataclass
class UnoOptions:
    """``objective_options`` of ``uno``: the voxel network's sizes and the ray samples."""

    network: VoxelNetConfig = field(default_factory=VoxelNetConfig)
    rays: RayConfig = field(default_factory=RayConfig)


class Also(Objective):
    """ALSO-style occupancy: BCE of the voxel network at the frame's occupancy queries.

    Validation (held-out frames, the same queries for every method): ``loss`` = ``occ``
    (query BCE), ``query_acc``, ``occ_iou``."""

    Options = AlsoOptions

    def build_model(self) -> nn.Module:
        return VoxelOccNet(self.cfg.model, self.options.network, self.grid)

    def targets(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """``(points [B, S, 3], labels [B, S])`` the loss is taken at."""
        return batch["queries"], batch["query_labels"]

    def loss(self, model: nn.Module, batch: dict) -> dict[str, torch.Tensor]:
        points, bidx, B = model_inputs(batch, self.cfg.model.input_key)
        at, labels = self.targets(batch)
        logits = model(points, bidx, B, at)["occ_logits"]
        occ = F.binary_cross_entropy_with_logits(logits, labels.to(logits.device, logits.dtype))
        return {"loss": occ, "occ": occ}

    @torch.no_grad()
    def val_sums(self, model: nn.Module, batch: dict) -> dict[str, torch.Tensor]:
        points, bidx, B = model_inputs(batch, self.cfg.model.input_key)
        return _query_sums(model(points, bidx, B, batch["queries"])["occ_logits"], batch["query_labels"])

    def val_metrics(self, s: dict[str, float]) -> dict[str, float]:
        m = _query_metrics(s)
        return {"loss": m["occ"], **m}


class Uno(Also):
    """UnO-style occupancy: BCE of the voxel network at samples along the frame's LiDAR rays
    (:func:`rolls_core.labels.rays.ray_samples`, drawn afresh every step from the batch's LiDAR
    points and origin; numpy generator seeded from the loop's torch RNG, so runs reproduce).
    Validation as :class:`Also` (the occupancy queries), so every method is scored alike."""

    Options = UnoOptions

    def targets(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        lidar = batch["lidar_points"].detach().cpu().numpy()
        bidx = batch["lidar_batch_idx"].detach().cpu().numpy()
        origins = batch["lidar_origin"].detach().cpu().numpy()
        seed = int(torch.randint(0, 2 ** 62, (1,)))
        rng = np.random.default_rng(seed)
        samples, labels = [], []
        for b in range(origins.shape[0]):  # one frame at a time; each call is vectorised
            s, lab = ray_samples(lidar[bidx == b], origins[b], rng, self.options.rays, self.grid)
            samples.append(s)
            labels.append(lab)
        dev = batch["queries"].device
        return torch.from_numpy(np.stack(samples)).to(dev), torch.from_numpy(np.stack(labels)).to(dev)
