"""Radar density of an evaluation: keep a fixed fraction of each radar scan's points.

``rolls eval --radar-keep F[,F2,...]`` scores every radar-input row (learned models and the
``raw_radar`` / ``raw_radar_smear`` reference rows alike) on the same thinned scan: per frame one
seeded random order of the scan's points (:func:`keep_order`, from the frame's own generator),
of which a fraction ``F`` keeps the first ``round(F * N)`` (:func:`kept_count`), in their original
order. The kept sets are nested: the points of 5% are among those of 25%. The LiDAR (truth and
LiDAR-input rows) is never thinned.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ..errors import RollsError


def parse_keep(text: str | float | Sequence[float]) -> tuple[float, ...]:
    """``"0.05,0.25,1"`` (or a number, or numbers) -> ``(0.05, 0.25, 1.0)``: distinct fractions in
    (0, 1], in the order given (``RollsError`` naming the bad value otherwise)."""
    items = text.split(",") if isinstance(text, str) else [text] if isinstance(text, (int, float)) else list(text)
    out: list[float] = []
    for item in items:
        try:
            f = float(item)
        except (TypeError, ValueError):
            raise RollsError(f"--radar-keep: {item!r} is not a number (give fractions in (0, 1], e.g. 0.05,0.25,1)")
        if not 0.0 < f <= 1.0:
            raise RollsError(f"--radar-keep: {f:g} is not in (0, 1]")
        if f in out:
            raise RollsError(f"--radar-keep: {f:g} given twice")
        out.append(f)
    if not out:
        raise RollsError("--radar-keep: no fraction given")
    return tuple(out)


def percent(fraction: float) -> str:
    """``0.05`` -> ``"5%"`` (how reports name a density)."""
    return f"{fraction * 100:g}%"


def kept_count(n: int, fraction: float) -> int:
    """Points kept of ``n`` at ``fraction``: ``round(fraction * n)``, halves rounded up."""
    return min(n, int(math.floor(fraction * n + 0.5)))


def keep_order(n: int, rng: np.random.Generator) -> np.ndarray:
    """``[n]`` int64: the frame's random order of its ``n`` radar points (one per frame, every density)."""
    return rng.permutation(n)


def thin(points: np.ndarray, fraction: float, order: np.ndarray) -> np.ndarray:
    """The first :func:`kept_count` points of ``order`` from ``points [N, C]``, in their original
    order (``fraction`` 1: ``points`` itself)."""
    if fraction >= 1.0:
        return points
    return points[np.sort(order[: kept_count(len(points), fraction)])]
