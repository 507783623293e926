"""Geometry and occupancy metrics of the evaluation protocol (DESIGN.md section 6).

Depth metrics take the rendered and measured depths of :func:`rolls_core.eval.render.render_depth`:

- ``L2 = mean |d^ - d|`` (m), the paper's "L2 error";
- ``AR = mean |d^ - d| / d`` (absolute relative error, unitless);
- ``CD = 1/2 (mean_p min_g |p - g|^2 + mean_g min_p |g - p|^2)`` (m^2) between the rendered
  points ``p = o + d^ u`` and the measured points ``g = o + d u``;
- ``NFCD``: CD with each cloud cropped *separately* to the near field (default
  ``x < 25.6 m, |y| < 12.8 m`` in the grid frame), so a point the prediction moved out of the
  near field no longer has a partner there, as in UnO.

Empty input is defined, never a crash: a mean over no rays, or a Chamfer distance with an
empty cloud (before or after cropping), is NaN. :class:`FrameMetrics` averages per sequence
over the frames where a metric is finite and counts the NaN frames per metric, so a report
can say "NFCD over 38 of 40 frames".

Occupancy metrics compare a predicted grid with a ground-truth voxel grid (``0`` free, else a
class id, as in ``/eval/occupancy_gt``): :func:`occupancy_iou`, :func:`per_class_iou`,
:func:`mean_iou`. An IoU whose union is empty is NaN.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ..errors import RollsError

# Metric names, in the paper's table order.
DEPTH_METRICS = ("CD", "NFCD", "AR", "L2")


def _cloud(points, name: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 3:
        raise RollsError(f"{name}: expected [N, >=3] points, got shape {p.shape}")
    p = p[:, :3]
    if not np.isfinite(p).all():
        raise RollsError(f"{name}: contains NaN or infinite coordinates")
    return p


@dataclass(frozen=True)
class NearField:
    """The near-field crop of NFCD in the grid frame (m): ``x < x_max`` and ``|y| < y_abs_max``."""

    x_max: float = 25.6
    y_abs_max: float = 12.8

    def validate(self) -> None:
        if not (self.x_max > 0 and self.y_abs_max > 0):
            raise RollsError(f"near_field: x_max and y_abs_max must be positive, got {self}")

    def mask(self, points: np.ndarray) -> np.ndarray:
        """``[N]`` bool: which of ``points [N, >=3]`` lie in the near field."""
        p = np.asarray(points)
        return (p[:, 0] < self.x_max) & (np.abs(p[:, 1]) < self.y_abs_max)


def depth_errors(rendered_depth, measured_depth) -> tuple[float, float]:
    """``(L2, AR)`` over rays: mean ``|d^ - d|`` (m) and mean ``|d^ - d| / d``; NaN for no rays.

    Args:
        rendered_depth, measured_depth: ``[M]`` depths (m); measured depths must be > 0.
    """
    dh = np.asarray(rendered_depth, dtype=np.float64).reshape(-1)
    d = np.asarray(measured_depth, dtype=np.float64).reshape(-1)
    if dh.shape != d.shape:
        raise RollsError(f"depth_errors: rendered {dh.shape} and measured {d.shape} depths differ in length")
    if d.size == 0:
        return math.nan, math.nan
    if not (np.isfinite(dh).all() and np.isfinite(d).all()):
        raise RollsError("depth_errors: depths contain NaN or infinite values")
    if (d <= 0).any():
        raise RollsError(f"depth_errors: {int((d <= 0).sum())} measured depths are <= 0 (AR divides by d)")
    err = np.abs(dh - d)
    return float(err.mean()), float((err / d).mean())


class CloudIndex:
    """A cloud prepared once for many Chamfer distances against it: its unique rows, their counts
    and a KD tree over them. ``rolls eval`` scores every row of a frame against the same measured
    cloud, so it builds this once per frame (:class:`MeasuredClouds`) instead of once per row.

    Args:
        points: ``[N, >=3]`` cloud (m); N may be 0.
        name: what error messages call it.
    """

    def __init__(self, points, name: str = "cloud"):
        self.points = _cloud(points, name)
        self.size = int(self.points.shape[0])
        self.unique, self.counts = _unique_rows(self.points) if self.size else (self.points, np.zeros(0))
        self.tree = cKDTree(self.unique) if self.size else None


def chamfer_distance(a, b, workers: int = -1) -> float:
    """Symmetric Chamfer distance (m^2): ``1/2 (mean_a min_b |a-b|^2 + mean_b min_a |b-a|^2)``.

    Args:
        a, b: ``[N, >=3]`` and ``[M, >=3]`` clouds in one frame (m), or a :class:`CloudIndex`
            of either. NaN if either is empty.
        workers: threads of the KD-tree queries (scipy's ``workers``; -1: every core). The
            queries are most of ``rolls eval``'s time per frame (two 50,000-point clouds: 0.24 s
            on one core of this project's 2-core machine, 0.17 s on both).
    """
    ia = a if isinstance(a, CloudIndex) else CloudIndex(a, "chamfer_distance: first cloud")
    ib = b if isinstance(b, CloudIndex) else CloudIndex(b, "chamfer_distance: second cloud")
    if ia.size == 0 or ib.size == 0:
        return math.nan
    d_ab, _ = ib.tree.query(ia.unique, k=1, workers=workers)
    d_ba, _ = ia.tree.query(ib.unique, k=1, workers=workers)
    return float(0.5 * (np.dot(d_ab**2, ia.counts) / ia.size + np.dot(d_ba**2, ib.counts) / ib.size))


def _unique_rows(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(unique rows [U, 3], counts [U])`` of ``p [N, 3]`` float64 (rows compared as bytes). A KD
    tree over many equal points degenerates: the rendered cloud of a row that is occupied
    everywhere stops every ray in one voxel, and 53,000 copies of one point took 5 s to query
    against 0.15 s for a spread cloud; the Chamfer means are the same over the unique rows
    weighted by their counts."""
    p = np.ascontiguousarray(p, dtype=np.float64)
    keys = p.view(np.dtype((np.void, p.dtype.itemsize * p.shape[1]))).ravel()
    _, first, counts = np.unique(keys, return_index=True, return_counts=True)
    return p[first], counts.astype(np.float64)


def near_field_chamfer_distance(a, b, near_field: NearField = NearField()) -> float:
    """Chamfer distance (m^2) after cropping each cloud to ``near_field`` on its own; NaN if
    either crop is empty."""
    pa, pb = _cloud(a, "near_field_chamfer_distance: first cloud"), _cloud(b, "near_field_chamfer_distance: second cloud")
    return chamfer_distance(pa[near_field.mask(pa)], pb[near_field.mask(pb)])


class MeasuredClouds:
    """The measured clouds of one frame, indexed once for every row scored on it: the whole cloud
    (CD) and its near-field crop (NFCD). :func:`render_depth`'s measured depths do not depend on
    the occupancy, so every row's :class:`~rolls_core.eval.render.RenderedRays` of one frame
    measures the same cloud; :meth:`get` checks that it does (and the crop is the same) and
    rebuilds when not."""

    def __init__(self):
        self._key: tuple[np.ndarray, NearField] | None = None
        self._index: tuple[CloudIndex, CloudIndex] | None = None

    def get(self, measured: np.ndarray, near_field: NearField) -> tuple[CloudIndex, CloudIndex]:
        """``(whole, near field)`` indexes of ``measured [M, 3]``."""
        if self._key is None or self._key[1] != near_field or not np.array_equal(self._key[0], measured):
            whole = CloudIndex(measured, "measured cloud")
            near = CloudIndex(whole.points[near_field.mask(whole.points)], "measured cloud (near field)")
            self._key, self._index = (measured, near_field), (whole, near)
        return self._index


def frame_metrics(rays, near_field: NearField = NearField(), measured: MeasuredClouds | None = None) -> dict:
    """The depth metrics of one frame from a :class:`~rolls_core.eval.render.RenderedRays`.

    ``measured``: a :class:`MeasuredClouds` shared by the rows of one frame (optional; the same
    numbers, the measured cloud's KD trees built once).

    Returns ``{"CD", "NFCD", "AR", "L2"}`` (floats, NaN where undefined) plus ``"rays"`` (rays
    that counted) and ``"hit_fraction"`` (share of rays that met the threshold before the exit).
    """
    l2, ar = depth_errors(rays.rendered_depth, rays.measured_depth)
    rendered = CloudIndex(rays.rendered_points(), "rendered cloud")
    whole, near = (measured or MeasuredClouds()).get(rays.measured_points(), near_field)
    n = len(rays)
    return {
        "CD": chamfer_distance(rendered, whole),
        "NFCD": chamfer_distance(rendered.points[near_field.mask(rendered.points)], near),
        "AR": ar,
        "L2": l2,
        "rays": n,
        "hit_fraction": float(rays.hit.mean()) if n else math.nan,
    }


def evaluate_frame(occupancy, grid, lidar_origin, lidar_points, occupancy_gt=None,
                   near_field: NearField = NearField(), threshold: float = 0.5,
                   measured: MeasuredClouds | None = None) -> dict:
    """Everything the protocol measures on one frame.

    Args:
        occupancy: ``[X, Y, Z]`` predicted occupancy probabilities on ``grid``.
        grid: the :class:`~rolls_core.grid.GridSpec`.
        lidar_origin: ``[3]`` LiDAR position in the grid frame (m).
        lidar_points: ``[N, >=3]`` evaluation LiDAR scan in the grid frame (the clean scan in
            simulated bags).
        occupancy_gt: optional ``[X, Y, Z]`` ground-truth voxels (0 free, else class id).
        measured: optional :class:`MeasuredClouds`, one per frame, shared by its rows.
    Returns:
        :func:`frame_metrics` plus ``"IoU"`` (:func:`occupancy_iou` at ``threshold``) when
        ``occupancy_gt`` is given.
    """
    from .render import render_depth

    out = frame_metrics(render_depth(occupancy, grid, lidar_origin, lidar_points, threshold=threshold), near_field,
                        measured)
    if occupancy_gt is not None:
        out["IoU"] = occupancy_iou(occupancy, occupancy_gt, threshold)
    return out


# ---- occupancy ----------------------------------------------------------------------------

def _same_shape(pred: np.ndarray, gt: np.ndarray, mask, name: str):
    if pred.shape != gt.shape:
        raise RollsError(f"{name}: prediction {pred.shape} and ground truth {gt.shape} differ in shape")
    if mask is None:
        return pred.reshape(-1), gt.reshape(-1)
    m = np.asarray(mask, dtype=bool)
    if m.shape != gt.shape:
        raise RollsError(f"{name}: mask {m.shape} and ground truth {gt.shape} differ in shape")
    return pred[m], gt[m]


def occupancy_iou(pred, gt, threshold: float = 0.5, mask=None) -> float:
    """IoU of occupied voxels: ``|P & G| / |P | G|`` with ``P = pred >= threshold``, ``G = gt > 0``.

    Args:
        pred: ``[X, Y, Z]`` occupancy probabilities.
        gt: ``[X, Y, Z]`` ground truth, 0 free, else occupied (a class id).
        mask: optional ``[X, Y, Z]`` bool, voxels that count (e.g. observed ones).
    Returns NaN when both are empty.
    """
    p, g = _same_shape(np.asarray(pred), np.asarray(gt), mask, "occupancy_iou")
    p, g = p >= threshold, g > 0
    union = int(np.count_nonzero(p | g))
    return float(np.count_nonzero(p & g) / union) if union else math.nan


def confusion_matrix(pred_labels, gt_labels, num_classes: int, ignore_index: int | None = None, mask=None) -> np.ndarray:
    """``[C, C]`` int64 counts, rows = ground-truth class, columns = predicted class.

    Labels are integers in ``[0, num_classes)``; ground-truth voxels equal to ``ignore_index``
    (and voxels outside ``mask``) are not counted.
    """
    if num_classes < 1:
        raise RollsError(f"confusion_matrix: num_classes must be >= 1, got {num_classes}")
    p, g = _same_shape(np.asarray(pred_labels), np.asarray(gt_labels), mask, "confusion_matrix")
    p, g = p.astype(np.int64), g.astype(np.int64)
    if ignore_index is not None:
        keep = g != ignore_index
        p, g = p[keep], g[keep]
    for name, lab in (("prediction", p), ("ground truth", g)):
        if lab.size and (lab.min() < 0 or lab.max() >= num_classes):
            raise RollsError(f"confusion_matrix: {name} labels must lie in [0, {num_classes}), "
                             f"got [{lab.min()}, {lab.max()}]")
    return np.bincount(g * num_classes + p, minlength=num_classes * num_classes).reshape(num_classes, num_classes)


def per_class_iou(pred_labels, gt_labels, num_classes: int, ignore_index: int | None = None, mask=None) -> np.ndarray:
    """``[C]`` float64 IoU per class, ``TP / (TP + FP + FN)``; NaN for a class absent from both."""
    cm = confusion_matrix(pred_labels, gt_labels, num_classes, ignore_index, mask)
    tp = np.diag(cm).astype(np.float64)
    union = cm.sum(0) + cm.sum(1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, tp / union, np.nan)


def mean_iou(iou_per_class, classes=None) -> float:
    """Mean of the finite per-class IoUs over ``classes`` (indices; default all), NaN if none.

    For semantic occupancy pass the non-free classes (e.g. ``range(1, C)``), as SSC
    benchmarks do.
    """
    iou = np.asarray(iou_per_class, dtype=np.float64)
    if classes is not None:
        iou = iou[np.asarray(list(classes), dtype=np.int64)]
    iou = iou[np.isfinite(iou)]
    return float(iou.mean()) if iou.size else math.nan


# ---- per-sequence averaging ---------------------------------------------------------------

@dataclass
class FrameMetrics:
    """Accumulates per-frame metric dicts of one sequence and averages them.

    Each frame counts once (the protocol averages per frame, not per ray). Non-finite values
    are left out of the mean and counted in ``nan_frames``; a metric with no finite value
    has mean NaN.
    """

    values: dict[str, list[float]] = field(default_factory=dict)
    frames: int = 0

    def add(self, metrics: dict) -> None:
        """Add one frame's ``{name: number}`` (non-numeric entries are ignored)."""
        self.frames += 1
        for k, v in metrics.items():
            if isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool):
                self.values.setdefault(k, []).append(float(v))

    def summary(self) -> dict:
        """``{name: mean over finite frames, ..., "frames": n, "nan_frames": {name: count}}``."""
        out: dict = {}
        nan_frames = {}
        for k, vs in self.values.items():
            a = np.asarray(vs, dtype=np.float64)
            ok = np.isfinite(a)
            out[k] = float(a[ok].mean()) if ok.any() else math.nan
            # A frame that lacked the key counts as NaN too.
            missing = self.frames - int(ok.sum())
            if missing:
                nan_frames[k] = missing
        out["frames"] = self.frames
        out["nan_frames"] = nan_frames
        return out


def average_sequences(per_sequence: dict[str, dict], metrics=DEPTH_METRICS) -> dict:
    """``{metric: mean over sequences}`` of per-sequence summaries (each sequence weighs one,
    as the paper's "mean" column); sequences where a metric is NaN are left out of its mean."""
    out = {}
    for k in metrics:
        vals = np.array([s.get(k, math.nan) for s in per_sequence.values()], dtype=np.float64)
        ok = np.isfinite(vals)
        out[k] = float(vals[ok].mean()) if ok.any() else math.nan
    out["sequences"] = len(per_sequence)
    return out
