"""The one training loop. Every stage runs through :func:`train`; stages differ only in config.

Read top to bottom: run directory (fresh or ``--resume``), data, model + objective, optimizer,
then per epoch: shuffle, forward, loss, backward, (clip), step, log; validate; checkpoint; plot.

Reproducibility: model initialisation is seeded with ``seed`` (the same on every process);
each epoch reseeds the global RNGs and the sampler from ``(seed, epoch, rank)``, so an epoch
computes the same thing whether the run got there in one go or through ``--resume``. The
checkpoint after every epoch holds weights, AdamW state, step counters, the RNG states (as
tensors: loadable with ``weights_only=True``) and the metric history, so resuming continues
bit for bit. A run stopped mid-epoch by ``max_steps`` resumes at the next batch of that epoch
(exact without augmentation; with it, the rest of that epoch draws fresh augmentations).

Distributed (``torchrun --nproc_per_node N``): DDP with BatchNorm statistics over the global
batch, a ``DistributedSampler`` splitting each global batch of ``batch_size`` frames into N
equal shares, loss terms rescaled to global means (:meth:`Dist.share`), so N processes
compute the same update as one process on the same global batch. Only rank 0 logs and saves.
"""
from __future__ import annotations

import math
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler, Sampler

from ..config import to_dict
from ..errors import RollsError
from . import distributed
from .config import RESUME_MUTABLE, TrainConfig
from .datasets import make_dataset, open_splits
from .history import RunLog
from .objectives import OBJECTIVES

CHECKPOINT = "last.pt"


def lr_at(step: int, total: int, cfg: TrainConfig) -> float:
    """Learning rate of optimizer step ``step`` (0-based) of ``total`` (the schedule's only state)."""
    lr, s = cfg.optim.lr, cfg.schedule
    if s.name == "none":
        return lr
    if s.name == "cosine":
        warm = min(s.warmup_steps, total)
        if step < warm:
            return lr * (step + 1) / warm
        t = (step - warm) / max(total - warm, 1)
    else:  # onecycle: linear rise from lr / div_factor, then cosine decay
        rise = max(int(round(s.pct_start * total)), 1)
        if step < rise:
            return lr / s.div_factor + (lr - lr / s.div_factor) * step / rise
        t = (step - rise) / max(total - rise, 1)
    lo = lr * s.min_lr_ratio
    return lo + 0.5 * (lr - lo) * (1.0 + math.cos(math.pi * min(t, 1.0)))


# ---- RNG state as tensors (checkpoints load with weights_only=True) --------------------------
def scaled_groups(groups: list[dict], model: nn.Module, lr_scale: dict[str, float]) -> list[dict]:
    """The objective's optimizer ``groups`` split by ``optim.lr_scale`` (parameter-name prefix ->
    factor, the longest matching prefix wins): each part's ``lr_scale`` is the group's times the
    factor. ``RollsError`` for a prefix that names no parameter of ``model``."""
    if not lr_scale:
        return groups
    names = {id(p): n for n, p in model.named_parameters()}

    def factor(name: str) -> float:
        hits = [k for k in lr_scale if name == k or name.startswith(k + ".")]
        return float(lr_scale[max(hits, key=len)]) if hits else 1.0

    unused = [k for k in lr_scale if not any(n == k or n.startswith(k + ".") for n in names.values())]
    if unused:
        raise RollsError(f"optim.lr_scale: no parameter of the model is named {', '.join(unused)} (or below it)")
    out = []
    for g in groups:
        parts: dict[float, list] = {}
        for p in g["params"]:
            parts.setdefault(factor(names.get(id(p), "")), []).append(p)
        out += [{**g, "params": ps, "lr_scale": float(g.get("lr_scale", 1.0)) * f} for f, ps in parts.items()]
    return out


def seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2 ** 32)
    torch.manual_seed(seed)


def rng_state() -> dict[str, torch.Tensor]:
    """The global python / numpy / torch (and CUDA) RNG states as tensors."""
    _, mt, pos, has_gauss, gauss = np.random.get_state()
    py_version, py_state, py_gauss = random.getstate()
    state = {"torch": torch.get_rng_state(),
             "numpy": torch.from_numpy(np.asarray(mt, dtype=np.int64)),
             "numpy_extra": torch.tensor([pos, has_gauss], dtype=torch.int64),
             "numpy_gauss": torch.tensor([gauss], dtype=torch.float64),
             "python": torch.tensor(py_state, dtype=torch.int64),
             "python_extra": torch.tensor([py_version, py_gauss is not None], dtype=torch.int64),
             "python_gauss": torch.tensor([py_gauss or 0.0], dtype=torch.float64)}
    if torch.cuda.is_available():
        state["cuda"] = torch.stack(torch.cuda.get_rng_state_all())
    return state


def set_rng_state(state: dict[str, torch.Tensor]) -> None:
    torch.set_rng_state(state["torch"])
    pos, has_gauss = (int(v) for v in state["numpy_extra"])
    np.random.set_state(("MT19937", state["numpy"].numpy().astype(np.uint32), pos, has_gauss,
                         float(state["numpy_gauss"][0])))
    version, has_py_gauss = (int(v) for v in state["python_extra"])
    random.setstate((version, tuple(int(v) for v in state["python"]),
                     float(state["python_gauss"][0]) if has_py_gauss else None))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(list(state["cuda"]))


def epoch_seed(seed: int, epoch: int, rank: int) -> int:
    """Seed of epoch ``epoch`` on process ``rank`` (distinct per epoch and process)."""
    return (seed * 1_000_003 + epoch * 1_009 + rank) % 2 ** 63


class SkipSampler(Sampler):
    """``base`` without its first ``skip`` indices (resuming inside an epoch)."""

    def __init__(self, base: Sampler, skip: int):
        self.base, self.skip = base, skip

    def __iter__(self):
        it = iter(self.base)
        for _ in range(self.skip):
            next(it)
        yield from it

    def __len__(self) -> int:
        return len(self.base) - self.skip


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


@dataclass
class TrainResult:
    """What :func:`train` leaves behind (the same on every process, except ``checkpoint``)."""

    model: nn.Module  # trained weights (unwrapped from DDP)
    step: int
    epochs_done: int
    history: list[dict] = field(default_factory=list)
    val: dict = field(default_factory=dict)  # last validation figures
    checkpoint: Path | None = None  # rank 0 only


def train(cfg: TrainConfig, out: str | Path, resume: bool = False) -> TrainResult:
    """Run (or ``resume``) training into the run directory ``out`` (``last.pt``, ``metrics.jsonl``,
    ``loss_curves.png``, ``config.yaml``). Joins the torchrun process group when there is one."""
    dist = distributed.setup(cfg.device)
    try:
        return _train(cfg, Path(out), resume, dist)
    finally:
        distributed.teardown(dist)


def _train(cfg: TrainConfig, out: Path, resume: bool, dist: distributed.Dist) -> TrainResult:
    from tqdm import tqdm

    from .state import init_weights, load_training_state, save_training_state

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = dist.device

    # ---- run directory: fresh, or the state of the last checkpoint ---------------------------
    state = None
    if resume:
        if not (out / CHECKPOINT).is_file():
            raise RollsError(f"--resume: {out} holds no {CHECKPOINT} to continue from")
        state = load_training_state(out / CHECKPOINT)
        check_resumable(state["train_config"], to_dict(cfg), out / CHECKPOINT)
    elif (out / CHECKPOINT).exists():
        raise RollsError(f"{out}: already holds a run ({CHECKPOINT}); pass --resume to continue it "
                         "or choose another --out")

    # ---- data ---------------------------------------------------------------------------------
    splits = open_splits(cfg.data, cfg.seed)
    if cfg.batch_size % dist.world:
        raise RollsError(f"batch_size {cfg.batch_size} must be divisible by the {dist.world} processes")
    if splits.n_train < cfg.batch_size:
        raise RollsError(f"data.cache: {splits.n_train} training frames, fewer than batch_size {cfg.batch_size}")
    per_rank = cfg.batch_size // dist.world
    steps_per_epoch = splits.n_train // cfg.batch_size  # drop_last: every step sees a full global batch
    schedule_steps = cfg.epochs * steps_per_epoch  # the lr schedule spans the full run ...
    total_steps = min(schedule_steps, cfg.max_steps or schedule_steps)  # ... max_steps only stops it early
    if 0 < splits.n_val < dist.world:
        raise RollsError(f"data: {splits.n_val} validation frames cannot be shared by {dist.world} processes")
    val_set = make_dataset(splits.val, None, cfg.seed, temporal=cfg.data.temporal,
                           temporal_eval=True) if splits.val else None

    def train_loader(epoch: int, skip_batches: int) -> DataLoader:
        # A fresh Dataset per epoch: its augmentation draws then depend on (seed, epoch, rank, index) only.
        from ..data.dataset import collate

        ds = make_dataset(splits.train, cfg.data.augment, cfg.seed, cfg.data.resample_queries, cfg.data.temporal)
        sampler = DistributedSampler(ds, num_replicas=dist.world, rank=dist.rank, shuffle=True,
                                     seed=cfg.seed, drop_last=True)
        sampler.set_epoch(epoch)
        gen = torch.Generator().manual_seed(epoch_seed(cfg.seed, epoch, dist.rank))  # worker seeds
        return DataLoader(ds, batch_size=per_rank, sampler=SkipSampler(sampler, skip_batches * per_rank),
                          drop_last=True, num_workers=cfg.num_workers, collate_fn=collate, generator=gen,
                          pin_memory=device.type == "cuda")

    # ---- model, objective, optimizer ----------------------------------------------------------
    seed_all(cfg.seed)  # identical initial weights on every process
    objective = OBJECTIVES[cfg.objective](cfg, splits.grid, dist)
    model = objective.build_model().to(device)
    if dist.world > 1:  # before the optimizer: the conversion makes new BatchNorm parameters
        model = distributed.sync_batchnorm(model, device)
    if cfg.init_from and state is None:
        missing, unused = init_weights(model, cfg.init_from, splits.grid,
                                       log=(lambda m: print(f"rolls train: {m}", file=sys.stderr)) if dist.is_main else None)
        if dist.is_main:
            print(f"rolls train: initialised from {cfg.init_from}; new: {len(missing)} tensors {missing[:4]}, "
                  f"unused: {len(unused)} {unused[:4]}", file=sys.stderr)
    groups = scaled_groups(objective.param_groups(model), model, cfg.optim.lr_scale)
    optimizer = torch.optim.AdamW(groups, lr=cfg.optim.lr, betas=tuple(cfg.optim.betas),
                                  eps=cfg.optim.eps, weight_decay=cfg.optim.weight_decay)
    step, epoch, batch_in_epoch, history = 0, 0, 0, []
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        step, epoch, batch_in_epoch = state["step"], state["epoch"], state["batch_in_epoch"]
        history = state["history"]
    train_model = model
    if dist.world > 1:
        train_model = nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)
    log = RunLog(out, history, enabled=dist.is_main)
    if dist.is_main:
        log.write_config(cfg)
        print(f"rolls train: {cfg.objective}, {splits.n_train} training / {splits.n_val} validation frames, "
              f"{steps_per_epoch} steps/epoch x {cfg.epochs} epochs (stop at step {total_steps}), "
              f"{dist.world} process(es) on {device}", file=sys.stderr)

    # ---- the loop -----------------------------------------------------------------------------
    val: dict = {}
    ckpt_path = None
    if step >= total_steps and dist.is_main:
        print(f"rolls train: {out} already reached step {step} of {total_steps}; raise epochs or max_steps "
              "to train further", file=sys.stderr)
    while step < total_steps:
        if batch_in_epoch == 0:
            seed_all(epoch_seed(cfg.seed, epoch, dist.rank))
        else:  # mid-epoch resume: the RNG continues where the checkpoint left it
            set_rng_state(state["rng"])
        loader = train_loader(epoch, batch_in_epoch)
        model.train()
        bar = tqdm(total=steps_per_epoch, initial=batch_in_epoch, desc=f"epoch {epoch + 1}/{cfg.epochs}",
                   disable=not (cfg.progress and dist.is_main), file=sys.stderr, dynamic_ncols=True)
        sums: dict[str, float] = {}
        n_steps, t0 = 0, time.perf_counter()
        for batch in loader:
            batch = to_device(batch, device)
            lr = lr_at(step, schedule_steps, cfg)
            for group in optimizer.param_groups:
                group["lr"] = lr * group.get("lr_scale", 1.0)
            terms = objective.loss(train_model, batch)
            optimizer.zero_grad(set_to_none=True)
            terms["loss"].backward()
            if cfg.optim.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
            optimizer.step()
            step += 1
            batch_in_epoch += 1
            n_steps += 1
            # loss terms averaged over processes: the global batch's values
            names = sorted(terms)
            values = dist.sum(torch.stack([terms[k].detach().float() for k in names])) / dist.world
            row = dict(zip(names, values.tolist()))
            for k, v in row.items():
                sums[k] = sums.get(k, 0.0) + v
            bar.update(1)
            bar.set_postfix({k: f"{v:.4f}" for k, v in row.items()}, refresh=False)
            if step % cfg.log_every == 0 or step == total_steps:
                log.add({"kind": "train", "step": step, "epoch": epoch + batch_in_epoch / steps_per_epoch,
                         "lr": lr, **row, "steps_per_s": n_steps / (time.perf_counter() - t0)})
            if step >= total_steps:
                break
        bar.close()
        rng = rng_state()  # before validation, so a mid-epoch resume continues the training stream
        if batch_in_epoch >= steps_per_epoch:
            epoch, batch_in_epoch = epoch + 1, 0

        # ---- validate, checkpoint, plot -------------------------------------------------------
        if val_set is not None:
            val = validate(objective, model, val_set, per_rank, cfg, dist)
        means = {k: v / max(n_steps, 1) for k, v in sums.items()}
        log.add({"kind": "epoch", "step": step, "epoch": epoch + batch_in_epoch / steps_per_epoch,
                 "train": means, "val": val, "seconds": time.perf_counter() - t0})
        if dist.is_main:
            print(f"rolls train: step {step}, epoch {epoch + batch_in_epoch / steps_per_epoch:.2f}: train "
                  + ", ".join(f"{k} {v:.4f}" for k, v in means.items())
                  + ("; val " + ", ".join(f"{k} {v:.4f}" for k, v in val.items()) if val else ""),
                  file=sys.stderr)
            common = dict(model=model, cfg=cfg, data=splits.summary(), metrics=val, step=step, epoch=epoch,
                          world=dist.world)
            ckpt_path = save_training_state(out / CHECKPOINT, **common, optimizer=optimizer.state_dict(),
                                            batch_in_epoch=batch_in_epoch, rng=rng, history=log.history)
            if batch_in_epoch == 0:  # keep each finished epoch's model
                save_training_state(out / f"epoch_{epoch:03d}.pt", **common)
            log.plot()
        dist.barrier()  # no process starts the next epoch before the checkpoint exists
    return TrainResult(model=model, step=step, epochs_done=epoch, history=log.history, val=val,
                       checkpoint=ckpt_path)


@torch.no_grad()
def validate(objective, model: nn.Module, val_set, per_rank: int, cfg: TrainConfig,
             dist: distributed.Dist) -> dict[str, float]:
    """Objective's validation figures over all held-out frames (each process takes every
    ``world``-th frame; sums are added over processes, so nothing is counted twice)."""
    from torch.utils.data import Subset

    from ..data.dataset import collate

    was_training = model.training
    model.eval()
    shard = Subset(val_set, range(dist.rank, len(val_set), dist.world))
    loader = DataLoader(shard, batch_size=per_rank, shuffle=False, num_workers=cfg.num_workers, collate_fn=collate)
    totals: dict[str, torch.Tensor] = {}
    for batch in loader:
        for k, v in objective.val_sums(model, to_device(batch, dist.device)).items():
            totals[k] = totals.get(k, 0.0) + v.detach().to(torch.float64).cpu()
    names = sorted(totals)
    summed = dist.sum(torch.stack([totals[k] for k in names]).to(dist.device)).cpu().tolist()
    model.train(was_training)
    return objective.val_metrics(dict(zip(names, summed)))


def check_resumable(saved: dict, now: dict, path: Path) -> None:
    """``RollsError`` when ``--resume`` is given a config that changes what the run computes."""
    def flat(d: dict, prefix: str = "") -> dict:
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out

    a, b = flat(saved), flat(now)
    changed = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and k.split(".")[0] not in RESUME_MUTABLE)
    if changed:
        raise RollsError(f"--resume: the config differs from the one {path} was trained with in {changed}; "
                         f"only {list(RESUME_MUTABLE)} may change")

