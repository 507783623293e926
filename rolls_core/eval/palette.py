"""The fixed rgb8 palette of the semantic classes (DESIGN.md section 4), numpy only.

One place for the colours of the node's ``/rolls/bev_segmentation/color`` image, the figures
and the docs: Cityscapes-like colours for id 0 empty / unlabeled (black), 1 ground (purple),
2 building/wall (dark grey), 3 vehicle (blue), 4 pedestrian (red), 5 vegetation (olive),
6 pole (light grey). In ground truth, 255 (occupied but unlabeled) is white and 254 (not observed
by the LiDAR: real-bag labels, ``rolls_core.labels.semantic.UNKNOWN``) mid grey; any other id is
magenta, so a foreign id shows up instead of passing for a class.
"""
from __future__ import annotations

import numpy as np

from ..errors import RollsError

CLASS_COLORS = np.array([[0, 0, 0], [128, 64, 128], [70, 70, 70], [0, 0, 142], [220, 20, 60], [107, 142, 35],
                         [153, 153, 153]], dtype=np.uint8)
UNLABELED_COLOR = np.array([255, 255, 255], np.uint8)
UNKNOWN_COLOR = np.array([255, 0, 255], np.uint8)  # foreign ids
UNOBSERVED_COLOR = np.array([96, 96, 96], np.uint8)

PALETTE = np.tile(UNKNOWN_COLOR, (256, 1))  # [256, 3] uint8: class id -> rgb
PALETTE[:len(CLASS_COLORS)] = CLASS_COLORS
PALETTE[255] = UNLABELED_COLOR
PALETTE[254] = UNOBSERVED_COLOR
PALETTE.setflags(write=False)


def colorize(labels) -> np.ndarray:
    """``[..., 3]`` uint8 rgb of the uint8 class ids ``labels [...]`` (a table lookup)."""
    a = np.asarray(labels)
    if a.dtype != np.uint8:
        if a.size and (a.min() < 0 or a.max() > 255):
            raise RollsError(f"colorize: class ids must lie in 0..255, got [{a.min()}, {a.max()}]")
        a = a.astype(np.uint8)
    return PALETTE[a]
