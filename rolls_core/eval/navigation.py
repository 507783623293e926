"""Navigation metrics: what a robot feels, scored only where the evaluation LiDAR observed.

Per frame (grid frame, the LiDAR at ``origin``: its position in the grid frame), inside the radar's field of
view (:func:`rolls_core.inference.visible_cells` of the Predictor's ``FovConfig`` at the bag's
radar pose):

* observed occupied: voxels holding an evaluation-scan hit;
* observed free: voxels a ray crossed before its hit (:func:`rolls_core.labels.semantic.observed_free`,
  a deterministic per-frame rng) that hold no hit (a hit wins: a grazing ray may cross the
  voxel of another ray's return); a ray onto the ground (a return within half a voxel height of
  the truth's ground under its column) stops one voxel height above its return, the rule of the
  training labels: it crossed the voxel layer that holds the ground surface metres before it hit
  it, and those voxels are occupied, not free (without the rule, at 0.4 m voxels, about half the
  observed ground-layer voxels of a 1.85 m LiDAR's scan were called free);
* everything else is unknown and not scored.

3D, a voxel predicted occupied at ``p >= 0.5``: ``obs_iou = TP / (TP + FP + FN)``,
``obs_precision = TP / (TP + FP)``, ``obs_recall = TP / (TP + FN)`` and
``obs_free_called_occupied = FP / observed free`` (TP: occupied and predicted, FP: free and
predicted, FN: occupied and not predicted). ``ece`` over the observed voxels, 10 equal-width
bins of p (p = 1 in the last): ``sum_b n_b / N |occupied share_b - mean p_b|``.
``obs_band_iou``: ``obs_iou`` over the observed voxels whose centre lies in the obstacle band
over the truth's ground (what stands on the ground, where a robot drives): the ground's own
layer, which a flat plane gets right, is left out, so a row is scored on the obstacles alone.
``obs_gt_iou``: :func:`~rolls_core.eval.metrics.occupancy_iou` against the simulator's
``/eval/occupancy_gt`` over the observed voxels only.

BEV, on the published grid (int8 0..100, -1 unknown) at Nav2's thresholds: a cell is published
occupied at ``>= 65`` and free at ``0..24``. Truth per visible column, with the obstacle band
``[low, high)`` of :class:`~rolls_core.inference.ObstacleConfig` above the mounting ground
under that column (grid z for ``reference: grid``): *obstacle* when the column holds an
evaluation hit whose height above the ground lies in the band; *free* when an observed free
voxel whose centre lies in the band is in the column and no such hit is; else unknown. The
ground is the base frame's z = 0 plane (:class:`NavScene`): z = 0 itself on a ground-aligned
grid; on a legacy LiDAR-frame grid, tilted in the grid frame when the LiDAR sits pitched on its mount, and heights are the hits' own, not their
voxels': with 0.4 m voxels the voxel holding the road often reaches into the band's lowest
0.25 m, and a voxel rule would call the road an obstacle. ``bev_obstacle_precision`` =
obstacle cells among the truth cells published occupied, ``bev_obstacle_recall`` = obstacle
cells published occupied, ``bev_obstacle_f1`` their harmonic mean; ``bev_obstacle_precision_near``
= truth cells published occupied that lie within one cell (the 8-neighbourhood) of an obstacle
cell, ``bev_obstacle_recall_near`` = obstacle cells within one cell of a cell published
occupied, ``bev_obstacle_f1_near`` their harmonic mean (a radar places a return a cell off at
range, and a costmap inflates every obstacle by more than a cell); ``bev_free_recall`` = free
cells published free, ``bev_obstacle_called_free`` = obstacle cells published free (the
dangerous error), and ``bev_decided`` = truth cells published occupied or free (not 25..64,
not -1).

The LiDAR sits higher than most radars and sees over the cars the radar cannot see past, so
part of the obstacle truth is out of the radar's sight. An obstacle cell is *in the radar's
sight* when one of its voxels holding a band hit can be seen from the radar: the segment from
the radar to that voxel's centre crosses no other voxel holding an evaluation hit before the
last ``SIGHT_MARGIN_VOXELS`` voxel edges (:func:`radar_line_of_sight`; what the LiDAR did not
see hides nothing, so this is an upper bound on what the radar saw). ``bev_obstacle_in_sight``
= share of the obstacle cells in sight (a property of the truth, the same in every row),
``bev_obstacle_recall_in_sight`` = obstacle cells in sight published occupied, and
``bev_obstacle_called_free_in_sight`` = obstacle cells in sight published free: the dangerous
error a radar can be held to, beside ``bev_obstacle_called_free`` over all of them. Free cells
alike: a free cell is in sight when one of its observed-free band voxels can be seen from the
radar (the same segment test); ``bev_free_in_sight`` = share of the free cells in sight, and
``bev_free_recall_in_sight`` = free cells in sight published free. What is out of sight the
radar gave no evidence for: a grid that keeps its dangerous error low there (-1, the shadow)
reaches at most ``bev_free_in_sight`` of ``bev_free_recall`` from what its radar saw.

``truth_ground: terrain`` (``rolls eval``'s default; ``--truth-ground plane`` for the plane)
measures the truth's band above the frame's own terrain (:func:`terrain_ground` of the frame's
ground-truth class volume: the simulator's ``/eval/occupancy_gt`` or labelled LiDAR), so a road
rising ahead is not an obstacle; frames without ground truth keep the plane and are counted. The
published grids are unchanged: the node's band stands on the flat mounting ground.

``height_mae`` (m): mean ``|published height - highest evaluation hit z|`` over the visible
columns holding at least one hit (grid z).

A ratio whose denominator is empty is NaN (left out of the sequence mean and counted).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import binary_dilation

from ..frames import ground_plane_z
from ..grid import GridSpec
from ..inference import FREE_BELOW as NAV2_FREE
from ..inference import OCCUPIED_FROM as NAV2_OCCUPIED  # Nav2's occupied_thresh 0.65 on the 0..100 grid

ECE_BINS = 10
# base frames tried, in order, for the mounting ground (REP 105: z = 0 on the ground)
BASE_FRAMES = ("base_footprint", "base_link")

OBS_METRICS = ("obs_iou", "obs_precision", "obs_recall", "obs_free_called_occupied", "ece", "obs_band_iou")
BEV_METRICS = ("bev_obstacle_precision", "bev_obstacle_recall", "bev_obstacle_f1", "bev_obstacle_precision_near",
               "bev_obstacle_recall_near", "bev_obstacle_f1_near", "bev_free_recall",
               "bev_obstacle_called_free", "bev_decided", "bev_obstacle_in_sight", "bev_obstacle_recall_in_sight",
               "bev_obstacle_called_free_in_sight", "bev_free_in_sight", "bev_free_recall_in_sight")
NAV_METRICS = OBS_METRICS + BEV_METRICS + ("height_mae",)
# metrics where lower is better (the rest: higher)
LOWER_IS_BETTER = ("obs_free_called_occupied", "ece", "bev_obstacle_called_free", "bev_obstacle_called_free_in_sight",
                   "height_mae")
# a target voxel is in the radar's sight when nothing blocks the segment up to this many voxel
# edges (the xy edge) before it: a wall seen at a slant crosses its own neighbouring voxels
SIGHT_MARGIN_VOXELS = 1.5
NEIGHBOURHOOD = np.ones((3, 3), bool)  # "within one cell" of the ``_near`` BEV metrics
SIGHT_CHUNK = 4096  # segments per vectorised pass of radar_line_of_sight (~100 samples each)


@dataclass(frozen=True)
class NavScene:
    """One bag's geometry for the navigation metrics (grid frame, m, rad).

    radar_xyz [3], radar_rpy [3]: the radar's pose; visible [X, Y] bool: the field of view;
    ground [X, Y] float64: grid-frame z of the ground under each column's centre (the base
    frame's z = 0 plane: tilted in the grid frame when the LiDAR is pitched or rolled on its
    mount), what the truth is measured from; ground_z: that ground under the radar, the
    mounting ground the rows know (flat, as the node's obstacle band takes it);
    ground_source: ``ground_z`` (set in the obstacle config: a flat ground), ``grid`` (a
    ground-aligned grid: z = 0), and for a legacy LiDAR-frame grid ``tf_static`` (a base frame in
    the bag) or ``ground_fit`` (:func:`rolls_core.data.ground.fit_ground` of the evaluation scans).
    """

    radar_xyz: np.ndarray
    radar_rpy: np.ndarray
    visible: np.ndarray
    ground: np.ndarray
    ground_z: float
    ground_source: str
    fov: object = None  # the FovConfig ``visible`` was made with (None: not recorded)
    # the radar's detection list (the sensor preset's max_detections; 0: not known or not applied) and its
    # detection threshold (dB, the model's scale): a full list's reach (rolls_core.sensors.saturated_reach)
    detection_limit: int = 0
    power_floor_db: float | None = None


@dataclass
class Prediction:
    """A method's output on one frame.

    occupancy [X, Y, Z] float32 probabilities; obstacle_grid [X, Y] int8 (0..100, -1) as
    published, or None (then :func:`published_grid` makes it); height_map [X, Y] float32 grid z
    (m), or None (then :func:`rolls_core.inference.occupancy_height`).
    """

    occupancy: np.ndarray
    obstacle_grid: np.ndarray | None = None
    height_map: np.ndarray | None = None


@dataclass
class ObservedTruth:
    """One frame's observed truth (module docstring): occupied / free [X, Y, Z] bool (inside
    the field of view), bev_obstacle / bev_free [X, Y] bool, top_z [X, Y] float (highest hit,
    NaN where the visible column holds none), in_sight [X, Y] bool (the obstacle cells in the
    radar's line of sight; None: not computed, the in-sight metrics are NaN), free_in_sight
    [X, Y] bool (the free cells in its line of sight; None alike), band [X, Y, Z] bool (the
    voxels whose centre lies in the obstacle band over the truth's ground, in visible columns;
    None: ``obs_band_iou`` is NaN)."""

    occupied: np.ndarray
    free: np.ndarray
    bev_obstacle: np.ndarray
    bev_free: np.ndarray
    top_z: np.ndarray
    in_sight: np.ndarray | None = None
    free_in_sight: np.ndarray | None = None
    band: np.ndarray | None = None


def base_from_tf(bag: str | Path, lidar_frame: str) -> np.ndarray | None:
    """``T_base_lidar`` (4x4) of the first of :data:`BASE_FRAMES` the bag's ``/tf_static``
    connects to ``lidar_frame``, or None."""
    from ..data.bags import static_transforms

    tf = static_transforms(bag)
    for base in BASE_FRAMES:
        t = tf.lookup(base, lidar_frame)
        if t is not None:
            return t
    return None


def scene_from_bag(bag: str | Path, report: dict, grid: GridSpec, fov, obstacle,
                   lidar_points: np.ndarray | None = None) -> NavScene:
    """The :class:`NavScene` of a bag from ``report`` (filled by
    :func:`rolls_core.data.bags.iter_paired_scans`): radar pose from ``extrinsic.T_grid_radar``,
    field of view ``fov`` (FovConfig); ground: ``obstacle.ground_z`` (flat) when set, else z = 0
    on a ground-aligned grid, else (legacy LiDAR-frame grid) the base frame's ground plane from
    ``/tf_static``, else from a ground-plane fit of ``lidar_points [N, >=3]`` (grid frame);
    the band over the ground under the radar is checked by
    :func:`~rolls_core.inference.mounting_ground` (a band outside the grid is refused)."""
    from ..data.ground import fit_ground
    from ..geometry import matrix_to_rpy
    from ..inference import mounting_ground, visible_cells

    t = np.asarray(report["extrinsic"]["T_grid_radar"], np.float64)
    xyz, rpy = t[:3, 3].copy(), np.asarray(matrix_to_rpy(t[:3, :3]))
    cx, cy = np.meshgrid(grid.axis_centers(0), grid.axis_centers(1), indexing="ij")
    if obstacle.ground_z is not None:
        t_base, source = None, "ground_z"
    elif grid.ground_aligned:
        t_base, source = np.eye(4), "grid"
    else:
        t_base, source = base_from_tf(bag, report.get("lidar_frame", "")), "tf_static"
        if t_base is None:
            pts = np.zeros((0, 3)) if lidar_points is None else lidar_points
            t_base = fit_ground(pts, where=f"{bag}: no base frame in /tf_static for the ground; ground fit").T_base_lidar
            source = "ground_fit"
    if t_base is None:
        ground_z = mounting_ground(grid, obstacle, float(xyz[2]))
        ground = np.full(grid.bev_shape, ground_z)
    else:
        ground = ground_plane_z(t_base, np.stack([cx, cy], axis=-1))
        ground_z = mounting_ground(grid, obstacle, float(xyz[2]), float(ground_plane_z(t_base, xyz[:2])))
    return NavScene(xyz, rpy, visible_cells(grid, fov, xyz, rpy), ground, ground_z, source, fov)


def _in_band(z, ground, obstacle) -> np.ndarray:
    """Whether grid-frame ``z`` lies in the obstacle band ``[low, high)`` over ``ground`` (same shape)."""
    lo, hi = obstacle.band
    h = z - ground if obstacle.reference == "ground" else z
    return (h >= lo) & (h < hi)


def terrain_ground(gt: np.ndarray, grid: GridSpec) -> np.ndarray | None:
    """``[X, Y]`` float64 grid-frame z of the terrain under each column from a ground-truth class
    volume ``gt [X, Y, Z]`` (class 1 = ground): the centre of the column's highest ground voxel;
    a column without one (under a building, outside the labelled area) takes the nearest column
    that has one. None when no voxel is ground."""
    from scipy.ndimage import distance_transform_edt

    from ..labels.frame import GROUND

    is_ground = np.asarray(gt) == GROUND
    has = is_ground.any(axis=2)
    if not has.any():
        return None
    Z = is_ground.shape[2]
    top = Z - 1 - np.argmax(is_ground[:, :, ::-1], axis=2)
    z = grid.z_range[0] + (top + 0.5) * grid.voxel_size[2]
    if not has.all():
        _, (ix, iy) = distance_transform_edt(~has, return_indices=True)
        z = z[ix, iy]
    return z.astype(np.float64)


def radar_line_of_sight(targets: np.ndarray, blockers: np.ndarray, grid: GridSpec, radar_xyz,
                        margin_voxels: float = SIGHT_MARGIN_VOXELS) -> np.ndarray:
    """``[M]`` bool: whether the voxel ``targets [M, 3]`` (int indices) can be seen from
    ``radar_xyz [3]`` (grid frame): the segment from the radar to the voxel's centre crosses no
    voxel of ``blockers [X, Y, Z]`` (bool) from one voxel edge past the radar to (not reaching)
    ``margin_voxels`` xy voxel edges before the centre, so the voxels next to the target (a wall
    seen at a slant) do not hide it. Sampled every half of the smallest voxel
    edge; samples outside the grid block nothing. Vectorised over the segments, a chunk of
    ``SIGHT_CHUNK`` at a time (bounded memory for a dense LiDAR's many targets)."""
    t = np.asarray(targets, np.int64).reshape(-1, 3)
    if len(t) > SIGHT_CHUNK:
        return np.concatenate([radar_line_of_sight(t[i:i + SIGHT_CHUNK], blockers, grid, radar_xyz, margin_voxels)
                               for i in range(0, len(t), SIGHT_CHUNK)])
    if len(t) == 0:
        return np.zeros(0, bool)
    r = np.asarray(radar_xyz, np.float64)[:3]
    edge = float(min(grid.voxel_size[:2]))
    step = 0.5 * float(min(grid.voxel_size))
    centre = grid.lower + (t + 0.5) * grid.voxel
    d = centre - r
    length = np.linalg.norm(d, axis=1)
    n = np.maximum(np.ceil((length - margin_voxels * edge - edge) / step).astype(np.int64), 0)  # s < L - margin
    ray = np.repeat(np.arange(len(t)), n)
    k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    s = edge + k * step
    pts = r + d[ray] * (s / length[ray])[:, None]
    inside = grid.in_bounds(pts)
    idx = grid.point_to_index(pts[inside])
    blocked = blockers[idx[:, 0], idx[:, 1], idx[:, 2]]
    hits = np.bincount(ray[inside][blocked], minlength=len(t))
    return hits == 0


def observed_truth(eval_points, origin, grid: GridSpec, scene: NavScene, obstacle, rng: np.random.Generator,
                   max_rays: int = 16384, free_margin: float = 0.4, ground: np.ndarray | None = None) -> ObservedTruth:
    """:class:`ObservedTruth` of one frame from the evaluation scan ``eval_points [N, >=3]``
    (grid frame, inside the grid) seen from ``origin [3]``; ``max_rays`` / ``free_margin`` as
    in :func:`~rolls_core.labels.semantic.observed_free`. BEV truth (module docstring) over the
    scene's ground under each column, or over ``ground [X, Y]`` (grid-frame z; e.g. the frame's
    terrain, :func:`terrain_ground`) when given; ``in_sight``: the obstacle cells the radar at
    ``scene.radar_xyz`` can see (:func:`radar_line_of_sight` through the voxels holding hits);
    ``free_in_sight``: the free cells with an observed-free band voxel it can see (the same test)."""
    from ..labels import height_map
    from ..labels.rays import ground_flags
    from ..labels.semantic import observed_free

    p = np.asarray(eval_points)[:, :3]
    p = p[grid.in_bounds(p)]
    idx = grid.point_to_index(p)
    hit = np.zeros(grid.shape, bool)
    hit[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    vis = scene.visible[:, :, None]
    occupied = hit & vis
    under = scene.ground if ground is None else np.asarray(ground, np.float64)
    under_p = under[idx[:, 0], idx[:, 1]]  # the truth's ground under each return
    # the training labels' ground rule: a ray onto a return within half a voxel of the ground
    # under its column stops one voxel height above it (it crossed the ground's layer)
    on_ground = ground_flags(p, grid, ground_z=under_p)
    free = observed_free(p, origin, grid, rng, max_rays, free_margin, ground=on_ground) & ~hit & vis
    band_hit = _in_band(p[:, 2], under_p, obstacle)
    bev_obstacle = np.zeros(grid.bev_shape, bool)
    bev_obstacle[idx[band_hit, 0], idx[band_hit, 1]] = True
    bev_obstacle &= scene.visible
    in_band = _in_band(grid.axis_centers(2)[None, None, :], under[:, :, None], obstacle)  # [X, Y, Z]
    bev_free = (free & in_band).any(axis=2) & ~bev_obstacle
    hmap, valid = height_map(p, grid)
    top_z = np.where(valid & scene.visible, hmap + grid.height_origin, np.nan)
    targets = np.unique(idx[band_hit], axis=0)
    targets = targets[bev_obstacle[targets[:, 0], targets[:, 1]]]
    seen = radar_line_of_sight(targets, hit, grid, scene.radar_xyz)
    in_sight = np.zeros(grid.bev_shape, bool)
    in_sight[targets[seen, 0], targets[seen, 1]] = True
    free_targets = np.argwhere(free & in_band & bev_free[:, :, None])
    seen = radar_line_of_sight(free_targets, hit, grid, scene.radar_xyz)
    free_in_sight = np.zeros(grid.bev_shape, bool)
    free_in_sight[free_targets[seen, 0], free_targets[seen, 1]] = True
    return ObservedTruth(occupied, free, bev_obstacle, bev_free, top_z, in_sight, free_in_sight, in_band & vis)


def published_grid(grid: GridSpec, obstacle, occupancy, scene: NavScene, radar_points=None) -> np.ndarray:
    """``[X, Y]`` int8 obstacle grid of a row that does not publish its own: the node's
    :func:`~rolls_core.inference.obstacle_band` on ``occupancy`` at the scene's field of view
    and mounting ground (``radar_points [N, >=3]``: the frame's radar, for radar-input rows)."""
    from ..inference import obstacle_band

    out, _ = obstacle_band(grid, obstacle, occupancy, scene.visible, scene.ground_z, radar_points, scene.radar_xyz[:2])
    return out


def ground_slab(grid: GridSpec, ground_z: float) -> np.ndarray:
    """``[X, Y, Z]`` float32: 1 in the voxel layer ``(bottom, top]`` that holds ``ground_z`` (grid z):
    a ground on a layer boundary (z = 0 of a ground-aligned grid whose floor is a whole number of
    voxels below it) fills the layer under it, the solid under the surface; else 0 (all 0 when
    the ground lies outside the grid)."""
    occ = np.zeros(grid.shape, np.float32)
    k = math.ceil((ground_z - grid.z_range[0]) / grid.voxel_size[2]) - 1
    if 0 <= k < grid.shape[2]:
        occ[:, :, k] = 1.0
    return occ


def radar_height(points, grid: GridSpec, ground_z: float) -> np.ndarray:
    """``[X, Y]`` float32 height map (grid z) of the raw radar rows: ``max(ground_z, highest
    radar point z)`` per column (points inside the grid)."""
    from ..labels import height_map

    h, valid = height_map(np.asarray(points)[:, :3], grid)
    return np.where(valid, np.maximum(h + grid.height_origin, ground_z), ground_z).astype(np.float32)


def _ratio(num, den) -> float:
    return float(num / den) if den else math.nan


def expected_calibration_error(p, occupied, bins: int = ECE_BINS) -> float:
    """``sum_b n_b / N |occupied share_b - mean p_b|`` over ``bins`` equal-width bins of
    ``p [N]`` in [0, 1] (p = 1 in the last bin); ``occupied [N]`` bool. NaN for N = 0."""
    p = np.asarray(p, np.float64).reshape(-1)
    y = np.asarray(occupied, bool).reshape(-1)
    if p.size == 0:
        return math.nan
    b = np.minimum((p * bins).astype(np.int64), bins - 1)
    sum_p = np.bincount(b, weights=p, minlength=bins)
    sum_y = np.bincount(b, weights=y.astype(np.float64), minlength=bins)
    return float(np.abs(sum_y - sum_p).sum() / p.size)  # n_b/N |y_b/n_b - p_b/n_b|


def _f1(precision: float, recall: float) -> float:
    """Their harmonic mean; 0 when both are 0, NaN when either is."""
    if precision + recall > 0:
        return 2 * precision * recall / (precision + recall)
    return 0.0 if precision == 0 and recall == 0 else math.nan


def navigation_metrics(pred: Prediction, truth: ObservedTruth, occupancy_gt=None, threshold: float = 0.5) -> dict:
    """The navigation metrics of one frame (module docstring) from a complete
    :class:`Prediction` (obstacle grid and height map set); ``obs_gt_iou`` when
    ``occupancy_gt [X, Y, Z]`` (0 free, else a class) is given."""
    from .metrics import occupancy_iou

    occ = np.asarray(pred.occupancy)
    observed = truth.occupied | truth.free
    p = occ[observed]
    y = truth.occupied[observed]
    called = p >= threshold
    tp = int(np.count_nonzero(called & y))
    fp = int(np.count_nonzero(called & ~y))
    fn = int(np.count_nonzero(~called & y))
    out = {"obs_iou": _ratio(tp, tp + fp + fn), "obs_precision": _ratio(tp, tp + fp),
           "obs_recall": _ratio(tp, tp + fn), "obs_free_called_occupied": _ratio(fp, int(np.count_nonzero(~y))),
           "ece": expected_calibration_error(p, y)}
    if truth.band is not None:  # the same counts over the observed voxels in the obstacle band
        in_band = truth.band[observed]
        tp_b = int(np.count_nonzero(called & y & in_band))
        out["obs_band_iou"] = _ratio(tp_b, tp_b + int(np.count_nonzero(in_band & (called ^ y))))
    else:
        out["obs_band_iou"] = math.nan
    g = np.asarray(pred.obstacle_grid)
    pub_occ = g >= NAV2_OCCUPIED
    pub_free = (g >= 0) & (g < NAV2_FREE)
    obst, free = truth.bev_obstacle, truth.bev_free
    n_obst, n_free = int(obst.sum()), int(free.sum())
    hit = int(np.count_nonzero(pub_occ & obst))
    called_occ = int(np.count_nonzero(pub_occ & (obst | free)))
    precision, recall = _ratio(hit, called_occ), _ratio(hit, n_obst)
    out.update(bev_obstacle_precision=precision, bev_obstacle_recall=recall,
               bev_obstacle_f1=_f1(precision, recall),
               bev_free_recall=_ratio(int(np.count_nonzero(pub_free & free)), n_free),
               bev_obstacle_called_free=_ratio(int(np.count_nonzero(pub_free & obst)), n_obst),
               bev_decided=_ratio(int(np.count_nonzero((pub_occ | pub_free) & (obst | free))), n_obst + n_free))
    # within one cell: the 8-neighbourhood of the published obstacles and of the true ones
    near_obst, near_pub = (binary_dilation(m, NEIGHBOURHOOD) for m in (obst, pub_occ))
    p_near = _ratio(int(np.count_nonzero(pub_occ & (obst | free) & near_obst)), called_occ)
    r_near = _ratio(int(np.count_nonzero(obst & near_pub)), n_obst)
    out.update(bev_obstacle_precision_near=p_near, bev_obstacle_recall_near=r_near,
               bev_obstacle_f1_near=_f1(p_near, r_near))
    sight = truth.in_sight
    n_sight = int(np.count_nonzero(sight)) if sight is not None else 0
    out.update(bev_obstacle_in_sight=_ratio(n_sight, n_obst) if sight is not None else math.nan,
               bev_obstacle_recall_in_sight=_ratio(int(np.count_nonzero(pub_occ & sight)), n_sight)
               if sight is not None else math.nan,
               bev_obstacle_called_free_in_sight=_ratio(int(np.count_nonzero(pub_free & sight)), n_sight)
               if sight is not None else math.nan)
    fsight = truth.free_in_sight
    n_fsight = int(np.count_nonzero(fsight)) if fsight is not None else 0
    out.update(bev_free_in_sight=_ratio(n_fsight, n_free) if fsight is not None else math.nan,
               bev_free_recall_in_sight=_ratio(int(np.count_nonzero(pub_free & fsight)), n_fsight)
               if fsight is not None else math.nan)
    cols = np.isfinite(truth.top_z)
    out["height_mae"] = (float(np.abs(np.asarray(pred.height_map, np.float64)[cols] - truth.top_z[cols]).mean())
                         if cols.any() else math.nan)
    if occupancy_gt is not None:
        out["obs_gt_iou"] = occupancy_iou(occ, occupancy_gt, threshold, mask=observed)
    return out
