"""Training / validation frames of a run: label caches -> split -> Datasets (rolls_core.data)."""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from torch.utils.data import ConcatDataset, Dataset

from ..data.dataset import AugmentConfig, RollsDataset, load_manifest, split_frames
from ..data.temporal import TemporalConfig
from ..data.shards import ShardReader
from ..errors import RollsError
from ..grid import GridSpec
from .config import CacheDataConfig


@dataclass
class Splits:
    """Frame indices of each cache in the training and validation sets, and their common grid."""

    grid: GridSpec
    train: list[tuple[Path, np.ndarray]]
    val: list[tuple[Path, np.ndarray]]

    @property
    def n_train(self) -> int:
        return int(sum(len(i) for _, i in self.train))

    @property
    def n_val(self) -> int:
        return int(sum(len(i) for _, i in self.val))

    def summary(self) -> dict:
        """What the model was trained on, for the checkpoint's model card:
        ``{"train_frames", "val_frames", "caches": {cache: {"train_frames", "val_frames", "bags", "config_hash"}},
        "input_range"}`` (:attr:`input_range`)."""
        caches: dict[str, dict] = {}
        for role, parts in (("train_frames", self.train), ("val_frames", self.val)):
            for cache, idx in parts:
                entry = caches.get(str(cache))
                if entry is None:
                    manifest = load_manifest(cache)
                    entry = caches[str(cache)] = {
                        "train_frames": 0, "val_frames": 0, "config_hash": manifest.get("config_hash"),
                        "bags": [b.get("path", b.get("stem")) for b in manifest.get("bags", []) if b.get("status") == "ok"]}
                entry[role] += int(len(idx))
        return {"train_frames": self.n_train, "val_frames": self.n_val, "caches": caches,
                "input_range": self.input_range}

    @functools.cached_property
    def input_range(self) -> dict | None:
        """The training frames' radar as the model sees it (``rolls_core.sensors.input_range``:
        power on the model's scale, points per scan inside the grid), before augmentation; None
        when the frames hold no radar point."""
        from ..sensors import input_range

        powers, counts = [], []
        for cache, idx in self.train:
            manifest = load_manifest(cache)
            first = 0
            for entry in manifest["shards"]:
                local = idx[(idx >= first) & (idx < first + entry["frames"])] - first
                first += entry["frames"]
                if local.size == 0:
                    continue
                arrays = ShardReader(Path(cache) / "shards" / entry["name"]).arrays  # memory-mapped
                offsets = np.asarray(arrays["radar_offsets"])
                per_frame = np.diff(offsets)
                counts.append(per_frame[local])
                chosen = np.zeros(per_frame.size, bool)
                chosen[local] = True
                powers.append(np.asarray(arrays["radar"][:, 3])[np.repeat(chosen, per_frame)])
        power = np.concatenate(powers)
        return input_range(power, np.concatenate(counts)) if power.size else None


def open_splits(cfg: CacheDataConfig, seed: int) -> Splits:
    """Read the caches' manifests and split their frames (``RollsError`` for a missing cache or
    caches built on different grids). Without ``val_cache``, each cache holds out whole bags
    (a contiguous tail when it has one bag) for validation (``rolls_core.data.split_frames``)."""
    grids: dict[str, GridSpec] = {}
    train, val = [], []
    for c in cfg.cache:
        path = Path(c)
        grids[c] = GridSpec.from_dict(load_manifest(path)["grid"])
        if cfg.val_cache:
            tr, va = split_frames(path, 0.0)[0], None
        else:
            tr, va = split_frames(path, cfg.val_fraction, by="bag", seed=seed)
        train.append((path, tr))
        if va is not None and len(va):
            val.append((path, va))
    for c in cfg.val_cache:
        path = Path(c)
        grids[c] = GridSpec.from_dict(load_manifest(path)["grid"])
        val.append((path, split_frames(path, 0.0)[0]))
    first = next(iter(grids))
    for c, g in grids.items():
        if g != grids[first]:
            raise RollsError(f"data: caches {first} and {c} were built on different grids "
                             f"({grids[first].to_dict()} vs {g.to_dict()})")
    splits = Splits(grids[first], train, val)
    if splits.n_train == 0:
        raise RollsError(f"data.cache: no training frames in {list(cfg.cache)}")
    return splits


def make_dataset(parts: list[tuple[Path, np.ndarray]], augment: AugmentConfig | None, seed: int,
                 resample_queries: bool = False, temporal: TemporalConfig | None = None,
                 temporal_eval: bool = False) -> Dataset:
    """One Dataset over the given frames of several caches (in order); ``resample_queries``,
    ``temporal`` and ``temporal_eval`` as :class:`~rolls_core.data.dataset.RollsDataset`."""
    sets = [RollsDataset(cache, idx, augment=augment, seed=seed, resample_queries=resample_queries,
                         temporal=temporal, temporal_eval=temporal_eval)
            for cache, idx in parts if len(idx)]
    return sets[0] if len(sets) == 1 else ConcatDataset(sets)
