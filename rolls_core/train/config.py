"""``TrainConfig``: everything one training run needs, loaded from YAML with overrides.

A stage is a config of the one loop in :mod:`rolls_core.train.loop`: ``params/train_stage1.yaml``
picks ``objective: stage1`` and the paper's defaults; later stages (teacher, stage2, baselines,
downstream heads) differ only in the objective, the model's ``input_key``, ``init_from`` and
numbers. Load with :func:`load_train_config` (``yaml.safe_load`` plus ``key.path=value``
overrides); unknown keys and bad values raise :class:`~rolls_core.errors.RollsError`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import load_config
from ..data.dataset import AugmentConfig
from ..data.temporal import TemporalConfig
from ..errors import RollsError
from ..model import ModelConfig
from ..model.ray_loss import ColumnLossConfig, RayLossConfig

SCHEDULES = ("none", "cosine", "onecycle")
DEVICES = ("auto", "cpu", "cuda")
# Keys that may change between a run and its ``--resume`` without changing what is computed
# (``epochs`` / ``max_steps`` extend the run; the rest are where and how fast it runs).
RESUME_MUTABLE = ("epochs", "max_steps", "num_workers", "device", "threads", "log_every", "progress")


@dataclass
class CacheDataConfig:
    """Which label caches (``rolls labels --out CACHE``) to train and validate on.

    Attributes:
        cache: training cache directories, read together as one dataset.
        val_cache: held-out cache directories; when empty, the last ``val_fraction`` of each
            training sequence's frames is held out instead (a contiguous tail, so validation
            frames are not neighbours of training frames).
        val_fraction: share of frames held out when ``val_cache`` is empty; 0 disables validation.
        augment: augmentation of the training split (never of validation): mirror in y, small
            yaw, radar point dropout (``rolls_core.data.dataset.AugmentConfig``); ``null`` for none.
        resample_queries: draw the training frames' occupancy queries afresh from their cached
            LiDAR points at every visit (same counts and offsets as the cache's); false (the
            paper) reuses the queries drawn once by ``rolls labels``. Validation keeps the cached ones.
        temporal: several radar scans per input (``rolls_core.data.temporal.TemporalConfig``:
            ``k_max``, ``val_k``, ``odom_dropout``, ``max_age_s``, ``moving_threshold``); ``k_max: 1``
            (default) is the single-scan input.
    """

    cache: list[str] = field(default_factory=list)
    val_cache: list[str] = field(default_factory=list)
    val_fraction: float = 0.1
    augment: AugmentConfig | None = field(default_factory=AugmentConfig)
    resample_queries: bool = False
    temporal: TemporalConfig = field(default_factory=TemporalConfig)

    def validate(self) -> None:
        self.temporal.validate()
        if not self.cache:
            raise RollsError("data.cache: no training cache given (a list of `rolls labels --out` directories)")
        if not 0.0 <= self.val_fraction < 1.0:
            raise RollsError(f"data.val_fraction must be in [0, 1), got {self.val_fraction}")


SUPERVISIONS = ("paper", "rays")


@dataclass
class LossConfig:
    """Stage-1 loss: L = w1 L_height^1 + w2 L_height^2 + w3 L_occ (paper eq. for stage 1)
    [+ w_rays L_rays].

    Attributes:
        supervision: ``paper`` (the paper's terms only) or ``rays`` (adds the dense ray term
            L_rays: importance-weighted BCE at voxels the LiDAR observed, drawn every step from
            the batch's ``ray_labels``; :mod:`rolls_core.model.ray_loss`).
        w_rays: weight of L_rays (``rays`` only).
        rays: its sampling (:class:`rolls_core.model.ray_loss.RayLossConfig`).
        w_columns: weight of the column term L_columns (0: off; ``rays`` only): the BCE of each
            sampled column's largest band logit against the LiDAR's obstacle / free column.
        columns: its sampling (:class:`rolls_core.model.ray_loss.ColumnLossConfig`).
    """

    w1: float = 1.0
    w2: float = 1.0
    w3: float = 1.0
    supervision: str = "paper"
    w_rays: float = 1.0
    rays: RayLossConfig = field(default_factory=RayLossConfig)
    w_columns: float = 0.0
    columns: ColumnLossConfig = field(default_factory=ColumnLossConfig)

    def validate(self) -> None:
        for k in ("w1", "w2", "w3", "w_rays", "w_columns"):
            if getattr(self, k) < 0:
                raise RollsError(f"loss.{k} must be >= 0, got {getattr(self, k)}")
        if self.supervision not in SUPERVISIONS:
            raise RollsError(f"loss.supervision must be one of {list(SUPERVISIONS)}, got {self.supervision!r}")
        self.rays.validate()
        self.columns.validate()
        if self.w_columns > 0 and self.supervision != "rays":
            raise RollsError("loss.w_columns needs loss.supervision: rays (the columns come from the ray labels)")


@dataclass
class OptimConfig:
    """AdamW (paper: lr 4e-4 for stage 1, 1e-4 for fine-tuning; weight decay 0.01).

    Attributes:
        grad_clip: clip the global gradient norm to this value; 0 disables clipping.
        lr_scale: learning-rate multipliers by parameter-name prefix, e.g. ``{occ_head.gate: 25}``
            (a prefix names a module or a parameter, as ``model.named_parameters()`` does): a layer
            new to a pre-trained network (``init_from``) can learn at a higher rate than the
            weights it joins. A prefix that names no parameter is an error.
    """

    lr: float = 4e-4
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    grad_clip: float = 0.0
    lr_scale: dict[str, float] = field(default_factory=dict)

    def validate(self) -> None:
        if not self.lr > 0:
            raise RollsError(f"optim.lr must be > 0, got {self.lr}")
        if self.weight_decay < 0 or self.grad_clip < 0 or not self.eps > 0:
            raise RollsError("optim: weight_decay and grad_clip must be >= 0 and eps > 0")
        if not all(0.0 <= b < 1.0 for b in self.betas):
            raise RollsError(f"optim.betas must be in [0, 1), got {list(self.betas)}")
        if not isinstance(self.lr_scale, dict):
            raise RollsError(f"optim.lr_scale must map parameter-name prefixes to factors, got {self.lr_scale!r}")
        for k, v in self.lr_scale.items():
            if not isinstance(k, str) or not k or isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                raise RollsError(f"optim.lr_scale: {k!r}: {v!r} must be a parameter-name prefix and a factor > 0")


@dataclass
class ScheduleConfig:
    """Learning-rate schedule, a pure function of the optimizer step (see ``loop.lr_at``).

    Attributes:
        name: ``none`` (constant lr), ``cosine`` (linear warm-up, cosine decay to
            ``lr * min_lr_ratio``) or ``onecycle`` (linear rise from ``lr / div_factor`` over
            ``pct_start`` of the run, then cosine decay to ``lr * min_lr_ratio``).
        warmup_steps: linear warm-up steps of ``cosine``.
    """

    name: str = "none"
    warmup_steps: int = 0
    min_lr_ratio: float = 0.0
    pct_start: float = 0.3
    div_factor: float = 25.0

    def validate(self) -> None:
        if self.name not in SCHEDULES:
            raise RollsError(f"schedule.name must be one of {list(SCHEDULES)}, got {self.name!r}")
        if self.warmup_steps < 0 or not 0.0 <= self.min_lr_ratio <= 1.0:
            raise RollsError("schedule: warmup_steps must be >= 0 and min_lr_ratio in [0, 1]")
        if not 0.0 < self.pct_start < 1.0 or not self.div_factor >= 1.0:
            raise RollsError("schedule: pct_start must be in (0, 1) and div_factor >= 1")


@dataclass
class TrainConfig:
    """One training run.

    Attributes:
        objective: the loss/metrics of this stage, a name in ``rolls_core.train.OBJECTIVES``.
        objective_options: extra settings of that objective (checked by the objective).
        data, model, loss, optim, schedule: see the classes above; ``model.input_key`` picks
            radar or LiDAR input.
        batch_size: global batch (frames per optimizer step, summed over all processes).
        epochs: passes over the training frames (paper: 7 for stage 1).
        max_steps: stop after this many optimizer steps in total (quick runs; the lr schedule
            still spans ``epochs``, so a resumed run continues the same schedule); 0 = no limit.
        init_from: checkpoint whose matching weights initialise the model (stage 2, heads).
        seed: seeds model initialisation, shuffling, augmentation.
        num_workers: DataLoader worker processes per training process.
        device: ``auto`` (cuda when available), ``cpu`` or ``cuda``.
        threads: torch intra-op threads per process; 0 keeps torch's default.
        log_every: optimizer steps between ``metrics.jsonl`` training rows.
        progress: show a tqdm progress bar (rank 0 only).
    """

    objective: str = "stage1"
    objective_options: dict[str, Any] = field(default_factory=dict)
    data: CacheDataConfig = field(default_factory=CacheDataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    batch_size: int = 16
    epochs: int = 7
    max_steps: int = 0
    init_from: str | None = None
    seed: int = 0
    num_workers: int = 0
    device: str = "auto"
    threads: int = 0
    log_every: int = 10
    progress: bool = True

    def validate(self) -> None:
        from .objectives import OBJECTIVES

        if self.objective not in OBJECTIVES:
            raise RollsError(f"objective: unknown {self.objective!r}; known: {sorted(OBJECTIVES)}")
        OBJECTIVES[self.objective].check_options(self.objective_options)
        self.data.validate()
        if self.batch_size < 1 or self.epochs < 1 or self.max_steps < 0:
            raise RollsError("batch_size and epochs must be >= 1 and max_steps >= 0")
        if self.num_workers < 0 or self.threads < 0 or self.log_every < 1:
            raise RollsError("num_workers and threads must be >= 0 and log_every >= 1")
        if self.device not in DEVICES:
            raise RollsError(f"device must be one of {list(DEVICES)}, got {self.device!r}")
        if self.init_from is not None and not Path(self.init_from).is_file():
            raise RollsError(f"init_from: checkpoint {self.init_from} does not exist")


def load_train_config(path: str | Path | None, overrides: list[str] | None = None) -> TrainConfig:
    """``TrainConfig`` from a YAML file (``None``: defaults) plus ``key.path=value`` overrides."""
    return load_config(TrainConfig, path, overrides)
