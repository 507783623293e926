"""Training data from bags: reading (rosbag1 / rosbag2), pairing, extrinsics, the label cache
and the PyTorch Dataset over it.

* :class:`LabelsConfig` / :class:`BagDataConfig` -- topics (presets), pairing tolerance, extrinsics.
* :func:`build_cache` -- ``rolls labels``: bags -> sharded cache + ``manifest.json``.
* :class:`RollsDataset`, :func:`collate`, :class:`AugmentConfig`, :func:`split_frames`,
  :func:`rank_indices` -- the training side (batch dict of ``docs/contracts.md``).
"""
from ..labels.frame import label_frame, occupancy_gt
from .cache import build_cache
from .config import PRESETS, BagDataConfig, CacheConfig, LabelsConfig

_TORCH_SIDE = ("AugmentConfig", "RollsDataset", "collate", "load_manifest", "rank_indices", "split_frames")


def __getattr__(name: str):
    # The Dataset side imports torch; keep `rolls labels --help` and the bag reader light.
    if name in _TORCH_SIDE:
        from . import dataset

        return getattr(dataset, name)
    raise AttributeError(name)


__all__ = [
    "PRESETS", "AugmentConfig", "BagDataConfig", "CacheConfig", "LabelsConfig", "RollsDataset", "build_cache",
    "collate", "label_frame", "load_manifest", "occupancy_gt", "rank_indices", "split_frames",
]
