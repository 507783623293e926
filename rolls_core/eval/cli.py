"""``rolls eval --checkpoint CKPT [--checkpoint ...] --bag BAG [--bag ...] --out REPORT``.

The UnO / 4D-Occ protocol of DESIGN.md section 6 over bags, for every method given:

* each radar scan paired with a LiDAR scan (``rolls_core.data.bags.iter_paired_scans``, the
  training reader: same topics, pairing and extrinsics) is one frame;
* evaluation rays: the scan of ``--eval-topic`` (default ``/lidar/points_clean`` when the
  bag has it, as simulated bags do, else the LiDAR topic itself), from the LiDAR origin (the
  LiDAR's position in the grid frame, ``PairedScan.lidar_origin``);
* radar-input methods get the frame's radar scan (in the grid frame); LiDAR-input methods get
  the LiDAR topic's scan (``/lidar/points``: in simulated fog or smoke, the degraded one);
* the reference rows are always included (``all_occupied``, ``ground_prior``, ``raw_radar``,
  ``raw_radar_smear``; :mod:`rolls_core.eval.baselines`), and ``<model>_no_input`` for every
  checkpoint (its output on an empty scan, computed once per bag); occupancy IoU against
  ``/eval/occupancy_gt`` when present;
* the navigation metrics (:mod:`rolls_core.eval.navigation`) where the evaluation LiDAR observed,
  inside the radar's field of view, at the bag's radar pose (``/tf_static`` or the config) and
  mounting ground; learned models that run through the Predictor are scored on their own
  published grid, every other row on :func:`rolls_core.inference.obstacle_band` of its occupancy;
* downstream heads are scored against the frame's ground truth by the cache's one code path
  (``rolls_core.labels.frame.frame_ground_truth``): the GT topic, else the LiDAR's per-point
  labels (unobserved voxels unknown, not scored). ``metrics.json["gt_source"]`` says which;
* ``--radar-keep F[,F2,...]`` (:mod:`rolls_core.eval.density`): every radar row, learned or
  reference, reads the same seeded random fraction F of each scan's points; several fractions
  are scored in one run (``metrics.json["by_radar_keep"]``, the top level being the first);
* the acceptance verdict of each learned model (:mod:`rolls_core.eval.acceptance`) is
  ``metrics.json["acceptance"]`` and a table in ``report.md``.

Metrics per frame (:func:`rolls_core.eval.metrics.evaluate_frame`,
:func:`rolls_core.eval.navigation.navigation_metrics`), averaged per sequence (= bag) and over
sequences. Writes ``REPORT/metrics.json`` (``{"sequences": {seq: {method: {...}}}, "mean":
{method: {...}}, "radar_keep": F, "acceptance": {...}, "radar_points_per_frame": {F: {seq: [n]}},
"methods": {...}, "navigation": {fov, obstacle, scenes}}``), ``REPORT/report.md``
(the paper's table layout, then the navigation tables) and ``REPORT/figures/<method>.png`` (one
row per sequence: input, LiDAR ground truth, predicted BEV, side slice; not for the rows that
ignore the frame), ``figures/<model>_grid.png`` per learned model (its published grid over the
observed truth) plus ``figures/stage2_vs_stage1.png`` when both stages are given.
The report is built in a temporary folder beside REPORT and renamed into place.

A checkpoint's method name comes from its stage and input (``stage1`` -> ``rolls_stage1``,
``also`` + LiDAR -> ``also_l``, ...); ``--checkpoint NAME=PATH`` names it explicitly.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

CLEAN_TOPIC = "/lidar/points_clean"
# what the BEV truth's obstacle band stands on (rolls_core.eval.navigation): the z = 0 plane, or each frame's terrain
TRUTH_GROUNDS = ("plane", "terrain")
STAGE_METHODS = {"stage1": "rolls_stage1", "stage2": "rolls_stage2", "teacher": "rolls_teacher"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..frames import GROUND_ESTIMATES, OCCLUSIONS

    parser.add_argument("--checkpoint", action="append", default=[], metavar="[NAME=]CKPT",
                        help="a trained method's checkpoint (repeatable); NAME defaults from its stage and input")
    parser.add_argument("--bag", action="append", required=True, metavar="BAG",
                        help="evaluation bag, one sequence each (repeatable)")
    parser.add_argument("--out", required=True, metavar="REPORT", help="report folder: metrics.json, report.md, figures/")
    parser.add_argument("--methods", nargs="+", default=None, metavar="NAME",
                        help="evaluate only these methods (default: every checkpoint given, and raw_radar)")
    parser.add_argument("--preset", default="simulator", help="topic preset of the bags (rolls labels presets)")
    parser.add_argument("--label-table", default=None, metavar="TABLE",
                        help="ids of the LiDAR's per-point label field (data.label_table: semantic_kitti, rolls or "
                             "a YAML path; default: the preset's); ground truth of bags without a GT topic")
    parser.add_argument("--eval-topic", default=None,
                        help=f"LiDAR topic of the evaluation rays (default: {CLEAN_TOPIC} if present, else the LiDAR topic)")
    parser.add_argument("--stride", type=int, default=1, help="evaluate every STRIDE-th radar scan (default 1)")
    parser.add_argument("--max-frames", type=int, default=0, help="at most this many frames per bag (0: all)")
    parser.add_argument("--device", default="cpu", help="torch device of the models (default cpu)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--no-figures", action="store_true", help="skip the figures")
    parser.add_argument("--bev-band", nargs=2, type=float, default=None, metavar=("Z_LO", "Z_HI"),
                        help="figures: BEV views show the max over voxel centres with z in [Z_LO, Z_HI) m "
                             "(grid frame; default all z; e.g. -1.4 3 leaves out the road under a 1.85 m LiDAR)")
    parser.add_argument("--sensor", default=None, metavar="PRESET",
                        help="radar sensor preset (data.sensor: sim, ti_iwr6843, ... or a YAML path; default: the "
                             "topic preset's)")
    parser.add_argument("--elevation-smear-deg", type=float, default=None, metavar="DEG",
                        help="the raw_radar_smear row's elevation half-angle, degrees (default: the sensor "
                             "preset's elevation_sigma_deg x SMEAR_SIGMAS, at least SMEAR_MIN_DEG; docs/readme/eval.md)")
    parser.add_argument("--radar-keep", default="1", metavar="F[,F2,...]",
                        help="keep a seeded random fraction F in (0, 1] of each radar scan's points for every radar "
                             "row (models and raw radar alike; the LiDAR untouched); a list (0.05,0.25,1) scores "
                             "each density in one run (default 1: all points)")
    parser.add_argument("--scans", type=int, default=None, metavar="K",
                        help="radar scans per model input, 1..8, motion-compensated by the bag's /odom (else the "
                             "radar's Doppler); default: the first checkpoint's recorded K, else 1. The reference "
                             "rows read the single scan")
    parser.add_argument("--k-scan-references", action="store_true",
                        help="the reference radar rows (raw_radar, raw_radar_smear) read the models' K-scan cloud "
                             "too: what accumulating scans gives without learning")
    parser.add_argument("--planar", action="store_true",
                        help="Doppler ego-velocity in the radar's xy plane (TI-like radars with a coarse elevation; "
                             "on by itself where the sensor preset says doppler_planar, as ti_iwr6843 does)")
    parser.add_argument("--truth-ground", choices=TRUTH_GROUNDS, default="terrain",
                        help="the truth's obstacle band stands on each frame's terrain from its ground truth (default: "
                             "a rising road is not an obstacle; a frame without ground truth keeps the plane, counted), "
                             "or on the base frame's z = 0 plane")
    parser.add_argument("--ground-estimate", choices=GROUND_ESTIMATES, default=None,
                        help="what every row's obstacle band stands on, as the node's obstacle.ground_estimate "
                             "(default: the first model's setting; terrain: a per-column ground that follows the "
                             "terrain)")
    parser.add_argument("--occlusion", choices=OCCLUSIONS, default=None,
                        help="what every row publishes for a would-be free cell behind a published obstacle, as the "
                             "node's obstacle.occlusion (default: the first model's setting; unknown: -1, off: the "
                             "model's value)")
    parser.add_argument("--saturated-reach", choices=("on", "off"), default=None,
                        help="a scan that filled the radar's detection list (the sensor preset's max_detections): "
                             "its would-be free cells beyond the list's reach are -1, as the node's "
                             "obstacle.saturated_reach (default: the first model's setting, off)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


@dataclass
class Method:
    """One evaluated row: its name, input (``radar``, ``lidar`` or ``none``: the output does not
    depend on the frame, computed once per bag) and ``predict(points [N, 5], scene) ->
    navigation.Prediction`` (grid frame; ``scene`` the bag's :class:`~.navigation.NavScene`)."""

    name: str
    input: str  # "radar" | "lidar" | "none"
    predict: Callable
    info: dict
    grid: object = None  # the checkpoint's GridSpec (None for the reference rows)
    downstream: object = None  # rolls_core.eval.downstream.DownstreamScores when the model has heads
    predictor: object = None  # the rolls_core.inference.Predictor of a learned radar model, else None
    learned: bool = False


def method_name(stage: str, input_key: str) -> str:
    """Report name of a checkpoint's method (``also`` + ``lidar`` -> ``also_l``)."""
    from ..model.voxel_net import BASELINE_STAGES

    if stage in BASELINE_STAGES:
        return f"{stage}_{'l' if input_key == 'lidar' else 'r'}"
    return STAGE_METHODS.get(stage, stage)


def _predictor_fn(predictor, published: bool = True) -> Callable:
    """``predict(points, scene)`` of a Predictor at the scene's radar pose and mounting ground:
    its occupancy, height map and (``published``) its own obstacle grid."""
    from dataclasses import replace

    from ..sensors import saturated_reach
    from .navigation import Prediction

    current = {}

    def predict(points, scene):
        if current.get("scene") is not scene:
            predictor.obstacle = replace(predictor.obstacle, ground_z=scene.ground_z)
            if scene.fov is not None:  # the sensor's field of view (sensor_fov), as the node sets it
                predictor.set_field_of_view(scene.fov)
            predictor.set_radar_pose_in_grid(scene.radar_xyz, scene.radar_rpy)  # the scene is in the grid frame
            current["scene"] = scene
        # a current scan that filled the radar's detection list: the grid is cut at its reach, as the node's
        now = points[points[:, 5] == 0] if points.shape[1] > 5 else points
        reach = saturated_reach(now[:, 3], len(now), scene.detection_limit, scene.power_floor_db,
                                predictor.fov.max_range_m)
        # the K-scan input carries the age last; a model without the age feature reads x y z power doppler
        r = predictor.predict(points if getattr(predictor, "age_feature", False) else points[:, :5], reach_m=reach)
        return Prediction(r.occupancy, r.obstacle_grid if published else None, r.height_map)

    return predict


def load_method(spec: str, device: str, grid=None) -> Method:
    """``[NAME=]PATH`` -> :class:`Method` (``RollsError`` for a bad file or another grid)."""
    from ..checkpoint import load
    from ..model.voxel_net import BASELINE_STAGES, load_baseline, occupancy_grid
    from .navigation import Prediction

    name, sep, path = spec.partition("=")
    if not sep or "/" in name or not name:
        name, path = "", spec
    ckpt = load(path, expected_grid=grid)
    input_key = ckpt.model_config.input_key
    info = {"checkpoint": str(path), "model_id": ckpt.model_id, "stage": ckpt.stage, "input": input_key,
            "grid": ckpt.grid.to_dict()}
    predictor = None
    if ckpt.stage in BASELINE_STAGES:
        model = load_baseline(ckpt, device)
        fn = lambda pts, scene: Prediction(occupancy_grid(model, pts))  # noqa: E731
    else:
        from ..inference import Predictor

        predictor = Predictor(ckpt, device=device, mode="fast")
        # a LiDAR-input model's own grid would floor its LiDAR returns as radar returns: the band decides
        fn = _predictor_fn(predictor, published=input_key == "radar")
    scores = None
    if ckpt.heads:  # bev_seg / occ_pred: per-class IoU against the bags' ground truth, over all frames
        from .downstream import DownstreamScores

        scores = DownstreamScores(ckpt.build_model(device), device)
    return Method(name or method_name(ckpt.stage, input_key), input_key, fn, info, ckpt.grid, scores, predictor,
                  learned=True)


def no_input_method(m: Method) -> Method:
    """``<model>_no_input``: the learned method ``m`` on an empty scan (what it learned about the
    world without reading its input); its obstacle grid comes from the band like a reference row's."""
    from .baselines import NO_INPUT

    fn = _predictor_fn(m.predictor, published=False) if m.predictor is not None else m.predict
    return Method(m.name + NO_INPUT, "none", fn, {"stage": "no_input", "input": "none", "model": m.name}, m.grid)


def reference_methods(grid, elevation_smear_deg: float) -> list[Method]:
    """The rows that need no learning (:data:`.baselines.REFERENCES`)."""
    from .baselines import REFERENCES, reference_prediction

    def fn(name):
        return lambda pts, scene: reference_prediction(name, pts, grid, scene, elevation_smear_deg)

    info = {"raw_radar_smear": {"elevation_smear_deg": elevation_smear_deg}}
    return [Method(name, inp, fn(name), {"stage": name, "input": inp, **info.get(name, {})})
            for name, (_, inp, _) in REFERENCES.items()]


def bag_topics(bag: Path) -> set[str]:
    """Topic names of a bag (``RollsError`` when it cannot be opened)."""
    from ..data.bags import _open
    from ..errors import RollsError

    try:
        reader = _open(bag)
        reader.open()
    except Exception as exc:  # rosbags raises several types for a bad file
        raise RollsError(f"{bag}: cannot open bag ({type(exc).__name__}: {exc})") from exc
    try:
        return {c.topic for c in reader.connections}
    finally:
        reader.close()


def _sequence_names(bags: list[Path]) -> list[str]:
    names: list[str] = []
    for b in bags:
        stem = b.name[: -len(b.suffix)] if b.suffix in (".mcap", ".db3", ".bag") else b.name
        name, k = stem, 2
        while name in names:
            name, k = f"{stem}_{k}", k + 1
        names.append(name)
    return names


def evaluate_bag(bag: Path, methods: list[Method], cfg, eval_topic: str | None, stride: int, max_frames: int,
                 progress: bool, keep_figure_frame: bool, gt_sources: dict | None = None, fov=None, obstacle=None,
                 scene_out: dict | None = None, skipped_out: list | None = None,
                 radar_keep: tuple[float, ...] = (1.0,), points_out: dict | None = None, scans: int = 1,
                 planar: bool = False, temporal_out: dict | None = None,
                 truth_ground: str = "terrain", k_scan_references: bool = False) -> tuple[dict, dict | None, int]:
    """Evaluate ``methods`` on one bag at each radar density of ``radar_keep``
    (:mod:`rolls_core.eval.density`). Returns ``({keep: {method: FrameMetrics}}, figure frame or
    None, frames)``; rows that do not read the radar are scored once and shared by every density;
    downstream heads and the figure frame use the first density. The figure frame is the middle evaluated frame: ``{"radar", "lidar", "eval",
    "occupancy": {method: [X, Y, Z]}, "obstacle_grid": {method: [X, Y] int8}, "truth":
    navigation.ObservedTruth, "index"}``. ``gt_sources`` (a dict) counts the frames per
    ground-truth source (``gt_topic`` / ``lidar_labels`` / ``none``). ``fov`` / ``obstacle``:
    the field of view and obstacle band of the navigation metrics (default the dataclasses');
    ``scene_out`` (a dict) gets the bag's radar pose and mounting ground; ``points_out`` (a dict)
    gets ``{keep: [radar points per evaluated frame]}``. ``scans``: the learned models read the last
    ``scans`` radar scans (:class:`~rolls_core.eval.dynamic.BagTemporal`; the reference rows the
    scan itself, or with ``k_scan_references`` the same K-scan cloud); ``temporal_out`` (a dict) gets its summary (``scans``, ``dynamic_*``,
    ``ego_velocity_error_median``). ``truth_ground``: ``plane`` or ``terrain``
    (:mod:`~rolls_core.eval.navigation`); frames scored on the plane for want of ground truth count
    in ``gt_sources`` as ``terrain_fallback``."""
    import copy
    from dataclasses import replace

    import numpy as np
    from tqdm import tqdm

    from ..data.bags import iter_paired_scans
    from ..data.cache import unique_stems
    from ..labels.frame import frame_ground_truth, frame_rng
    from ..errors import RollsError
    from ..config import to_dict
    from ..inference import FovConfig, ObstacleConfig, occupancy_height
    from ..sensors import sensor_fov
    from .density import keep_order, thin
    from .dynamic import BagTemporal
    from .metrics import FrameMetrics, MeasuredClouds, evaluate_frame
    from .navigation import (Prediction, navigation_metrics, observed_truth, published_grid,
                             scene_from_bag, terrain_ground)

    grid = cfg.grid
    fov = fov or FovConfig()
    obstacle = obstacle or ObstacleConfig()
    topics = bag_topics(bag)
    topic = eval_topic or (CLEAN_TOPIC if CLEAN_TOPIC in topics else cfg.data.lidar_topic)
    if topic not in topics:
        raise RollsError(f"{bag}: no evaluation LiDAR topic {topic!r} (topics: {sorted(topics)})")
    # pass 1: the evaluation scans (in-grid points only: only their rays count)
    ecfg = copy.deepcopy(cfg)
    ecfg.data.lidar_topic, ecfg.data.gt_topic, ecfg.data.lidar_label_field = topic, None, None
    evals = {}
    report: dict = {}
    origin = np.zeros(3)
    for scan in iter_paired_scans(bag, ecfg, report):
        if scan.index % stride == 0:
            evals[scan.index] = scan.lidar[grid.in_bounds(scan.lidar), :3].copy()
            origin = scan.lidar_origin  # the LiDAR's position in the grid frame: one pose per bag
    chosen = sorted(i for i, e in evals.items() if len(e))
    if max_frames:
        chosen = chosen[:: max(1, math.ceil(len(chosen) / max_frames))][:max_frames]
    if not chosen:
        raise RollsError(f"{bag}: no paired frame with evaluation LiDAR points in the grid")
    if skipped_out is not None:  # bad clouds the reader skipped, one line each (pass 1 reads every cloud)
        from ..data.bags import format_skipped

        skipped_out.extend(format_skipped(e) for e in report.get("skipped_clouds", []))
    ground_scans = [evals[i] for i in chosen[:3]]  # a legacy grid without a base frame fits its ground on them
    sensor = cfg.data.radar_sensor(bag)  # the preset that decodes this bag's radar
    fov = sensor_fov(fov, sensor)  # the radar's azimuth and reach: scored inside them
    scene = scene_from_bag(bag, report, grid, fov, obstacle, np.concatenate(ground_scans))
    if obstacle.saturated_reach and sensor.max_detections:  # a full detection list is cut at its reach
        scene = replace(scene, detection_limit=int(sensor.max_detections), power_floor_db=sensor.detection_floor_db())
    if scene_out is not None:
        scene_out.update(radar_xyz=scene.radar_xyz.round(6).tolist(), radar_rpy=scene.radar_rpy.round(6).tolist(),
                         ground_z=round(scene.ground_z, 6), ground_source=scene.ground_source,
                         visible_cells=int(scene.visible.sum()), fov=to_dict(fov))
    chosen_set = set(chosen)
    figure_index = chosen[len(chosen) // 2] if keep_figure_frame else None
    once = {m.name: FrameMetrics() for m in methods if m.input != "radar"}  # shared by every density
    sums = {k: {m.name: once[m.name] if m.name in once else FrameMetrics() for m in methods} for k in radar_keep}
    figure = None
    stem = unique_stems([bag])[0]  # the cache's name of the bag: the same rays mark the same voxels free
    gt_sources = {} if gt_sources is None else gt_sources

    def complete(pred: Prediction, radar_points) -> Prediction:
        """The published grid and height map of a row that does not make its own."""
        if pred.obstacle_grid is None:
            pred.obstacle_grid = published_grid(grid, obstacle, pred.occupancy, scene, radar_points)
        if pred.height_map is None:
            pred.height_map = occupancy_height(pred.occupancy, grid, scene.ground_z)
        return pred

    # rows that do not read the frame: once per bag
    empty = np.zeros((0, 5), np.float32)
    fixed = {m.name: complete(m.predict(empty, scene), None) for m in methods if m.input == "none"}
    bar = tqdm(total=len(chosen), desc=bag.name, disable=not progress, file=sys.stderr, dynamic_ncols=True)
    planar = planar or sensor.doppler_planar  # a coarse-elevation radar: in its xy plane
    temporal = BagTemporal(bag, grid, np.asarray(report["extrinsic"]["T_grid_radar"]), scans, planar, with_age=True,
                           elevation_sigma_deg=sensor.elevation_sigma_deg)
    # pass 2: radar, the LiDAR topic's scan (LiDAR-input methods) and ground truth
    for scan in iter_paired_scans(bag, cfg):
        model_radar = temporal.step(scan.radar, scan.radar_ns, scan.index in chosen_set)  # every scan: the buffer
        if scan.index not in chosen_set:
            continue
        eval_pts = evals.pop(scan.index)
        truth = frame_ground_truth(scan.lidar, origin, cfg, frame_rng(cfg.cache.seed, stem, scan.index, stream=1),
                                   scan.gt, scan.lidar_labels)
        gt, bev, source = truth if truth is not None else (None, None, "none")
        gt_sources[source] = gt_sources.get(source, 0) + 1
        iou_gt = gt if source == "gt_topic" else None  # occupancy IoU: complete (simulator) GT only
        terrain = None
        if truth_ground == "terrain":
            terrain = terrain_ground(gt, grid) if gt is not None else None
            if terrain is None:  # no ground truth in this frame: scored on the plane, counted
                gt_sources["terrain_fallback"] = gt_sources.get("terrain_fallback", 0) + 1
        observed = observed_truth(eval_pts, origin, grid, scene, obstacle,
                                  frame_rng(cfg.cache.seed, stem, scan.index, stream=2), cfg.data.label_rays,
                                  cfg.data.label_free_margin, ground=terrain)
        lidar_in = scan.lidar[grid.in_bounds(scan.lidar)]
        # one order per frame (its own stream): every row and density thins the scan the same way
        order = keep_order(len(scan.radar), frame_rng(cfg.cache.seed, stem, scan.index, stream=3))
        occs, grids = {}, {}
        measured = MeasuredClouds()  # the frame's measured cloud, indexed once for every row
        # the K-scan input thins in its own order (stream 4): its current scan is its last rows
        model_order = order if scans == 1 else keep_order(len(model_radar), frame_rng(cfg.cache.seed, stem, scan.index,
                                                                                      stream=4))
        for ki, keep in enumerate(radar_keep):
            radar = thin(scan.radar, keep, order)  # every reference radar row of this density reads these points
            model_in = radar if scans == 1 else thin(model_radar, keep, model_order)
            single = radar  # the downstream heads and the figure keep the scan itself
            if k_scan_references and scans > 1:  # x y z power doppler of the K-scan cloud (the age left out)
                radar = model_in[:, :5]
            if points_out is not None:
                points_out.setdefault(keep, []).append(len(radar))
            for m in methods:
                if m.input != "radar" and ki:  # reads no radar: scored once, shared by every density
                    continue
                if m.input == "none":
                    pred = fixed[m.name]
                else:
                    points = (model_in if m.predictor is not None else radar) if m.input == "radar" else lidar_in
                    pred = complete(m.predict(points, scene), points if m.input == "radar" else None)
                frame = evaluate_frame(pred.occupancy, grid, origin, eval_pts, iou_gt, measured=measured)
                frame.update(navigation_metrics(pred, observed, iou_gt))
                sums[keep][m.name].add(frame)
                if ki == 0 and m.downstream is not None and gt is not None:
                    m.downstream.add_frame(single if m.input == "radar" else lidar_in, gt, bev)
                if ki == 0 and scan.index == figure_index:
                    occs[m.name], grids[m.name] = pred.occupancy, pred.obstacle_grid
            if ki == 0 and scan.index == figure_index:
                figure = {"index": scan.index, "radar": single, "lidar": lidar_in, "eval": eval_pts, "occupancy": occs,
                          "obstacle_grid": grids, "truth": observed}
        bar.update(1)
    bar.close()
    if temporal_out is not None:
        temporal_out.update(temporal.summary())
    return sums, figure, len(chosen)


def write_figures(folder: Path, figures: dict[str, dict], methods: list[Method], grid, z_band=None) -> list[Path]:
    """``<method>.png`` (one row per sequence; not for the rows that ignore the frame),
    ``<model>_grid.png`` per learned model (its published grid over the observed truth) and
    ``stage2_vs_stage1.png`` into ``folder``."""
    from .figures import PanelRow, panel_figure

    from .figures import PublishedGridRow, published_grid_figure

    out = []
    for m in methods:
        if m.input == "none":  # the same output every frame: its numbers say enough
            continue
        rows = []
        for seq, fig in figures.items():
            if fig is None or m.name not in fig["occupancy"]:
                continue
            lidar_input = m.input == "lidar"
            rows.append(PanelRow(f"{m.name} / {seq} (scan {fig['index']})",
                                 fig["lidar"] if lidar_input else fig["radar"], fig["eval"], fig["occupancy"][m.name],
                                 input_label="LiDAR input" if lidar_input else "radar input"))
        if rows:
            out.append(panel_figure(folder / f"{m.name}.png", rows, grid, z_band=z_band))
        grids = [PublishedGridRow(f"{m.name} / {seq} (scan {fig['index']})", fig["obstacle_grid"][m.name],
                                  fig["truth"].bev_obstacle, fig["truth"].bev_free, fig["truth"].in_sight)
                 for seq, fig in figures.items() if fig is not None and m.name in fig["obstacle_grid"]]
        if m.learned and grids:
            out.append(published_grid_figure(folder / f"{m.name}_grid.png", grids, grid))
    names = {m.name for m in methods}
    if {"rolls_stage1", "rolls_stage2"} <= names:
        out.append(stage2_figure(folder / "stage2_vs_stage1.png", figures, grid, z_band=z_band))
    return out


def stage2_figure(path: Path, figures: dict[str, dict], grid, threshold: float = 0.5, z_band=None) -> Path:
    """Per sequence: stage-1 BEV, stage-2 BEV, and the change (red: occupied in stage 1 only,
    i.e. what stage 2 removed; blue: added by stage 2), over the LiDAR ground truth; BEV = any
    voxel of the column with its centre z in ``z_band`` (default all)."""
    import matplotlib.pyplot as plt
    import numpy as np

    from .figures import _band, plot_bev, save_figure

    seqs = [s for s, f in figures.items() if f is not None and "rolls_stage1" in f["occupancy"]]
    fig, axes = plt.subplots(len(seqs), 3, figsize=(12, 4.2 * len(seqs)), squeeze=False)
    for r, seq in enumerate(seqs):
        f = figures[seq]
        zs = _band(grid, 2, z_band)
        s1 = f["occupancy"]["rolls_stage1"][:, :, zs] >= threshold
        s2 = f["occupancy"]["rolls_stage2"][:, :, zs] >= threshold
        ax = axes[r]
        band = "" if z_band is None else f", z in [{z_band[0]:g}, {z_band[1]:g}) m"
        plot_bev(ax[0], s1.any(axis=2).astype(np.float32), grid, f["eval"], f"{seq}: stage 1 (>= {threshold:g}{band})", "r", 0.03)
        plot_bev(ax[1], s2.any(axis=2).astype(np.float32), grid, f["eval"], f"{seq}: stage 2 (>= {threshold:g}{band})", "r", 0.03)
        removed = (s1 & ~s2).any(axis=2)
        added = (s2 & ~s1).any(axis=2)
        change = np.zeros((*grid.bev_shape, 3), np.float32)
        change[removed] = (1.0, 0.2, 0.2)
        change[added] = (0.3, 0.5, 1.0)
        (x0, x1), (y0, y1) = grid.x_range, grid.y_range
        ax[2].imshow(change, origin="lower", extent=(y0, y1, x0, x1), interpolation="nearest", aspect="equal")
        e = f["eval"]
        ax[2].scatter(e[:, 1], e[:, 0], s=0.05, c="w", linewidths=0)
        ax[2].set_xlim(y1, y0)
        ax[2].set_ylim(x0, x1)
        ax[2].set_title(f"removed by stage 2 (red, {int((s1 & ~s2).sum())} voxels), "
                        f"added (blue, {int((s2 & ~s1).sum())})", fontsize=9)
        ax[2].set_xlabel("y (m)")
        ax[2].set_ylabel("x (m)")
    fig.tight_layout()
    return save_figure(fig, path)


def navigation_markdown(results: dict, methods: list[Method], has_iou: bool) -> str:
    """The report's navigation section: the table over the mean of the sequences, one table per
    sequence, and where each learned model loses to ``ground_prior`` or ``raw_radar_smear``."""
    from .navigation import NAV_METRICS
    from .report import HIGHER_IS_BETTER, losses, metric_table

    metrics = NAV_METRICS + (("obs_gt_iou",) if has_iou else ())
    learned = [m.name for m in methods if m.learned]
    fallback = sum(int(v.get("terrain_fallback", 0)) for v in results.get("gt_source", {}).values())
    lines = ["## Navigation", "",
             "Scored only where the evaluation LiDAR observed, inside the radar's field of view: voxels holding "
             "a hit are occupied, voxels a ray crossed before its hit are free, the rest is not scored. `obs_*`: "
             "voxels at p >= 0.5; `ece`: calibration over those voxels (10 bins); `bev_*`: the published grid "
             "at Nav2's thresholds (occupied >= 65, free < 25) against the obstacle band's observed truth; "
             "`bev_obstacle_called_free` is the dangerous error, and `*_in_sight` scores only the obstacle (free) "
             "cells in the radar's line of sight (`bev_obstacle_in_sight`, `bev_free_in_sight`: their share; the "
             "LiDAR sees over what hides the rest from the radar); the band stands on "
             + ("each frame's terrain (`--truth-ground terrain`: a rising road is no obstacle"
                + (f"; {fallback} frame{'s' if fallback != 1 else ''} without ground truth on the base frame's "
                   "z = 0 plane" if fallback else "") + ")"
                if results.get("navigation", {}).get("truth_ground") == "terrain" else "the base frame's z = 0 plane")
             + ("; the grids publish -1 in the radar's shadow behind solid obstacles (`obstacle.occlusion: "
                "unknown`: not free, not scored as free)"
                if results.get("navigation", {}).get("obstacle", {}).get("occlusion", "off") == "unknown"
                else "; the grids carry no shadow (`--occlusion off`)")
             + ("; a scan that filled the radar's detection list publishes its would-be free cells beyond the "
                "list's reach as -1 (`--saturated-reach on`)"
                if results.get("navigation", {}).get("obstacle", {}).get("saturated_reach") else "")
             + "; `height_mae` (m): the published height map "
             "against the highest LiDAR return per observed column"
             + ("; `obs_gt_iou`: IoU against `/eval/occupancy_gt` over the observed voxels" if has_iou else "")
             + ". Lower is better for " + ", ".join(f"`{k}`" for k in metrics if k not in HIGHER_IS_BETTER)
             + ", higher for the rest; best in bold.", "",
             "Mean over sequences:", "", metric_table(results["mean"], metrics)]
    if learned:
        lines += ["Where a learned model loses to `ground_prior` or `raw_radar_smear` (mean over sequences):", "",
                  *losses(results["mean"], learned, metrics), ""]
    for seq, by_method in results["sequences"].items():
        lines += [f"Sequence {seq}:", "", metric_table(by_method, metrics)]
    return "\n".join(lines) + "\n"


def keep_line(keep: float, by_keep: dict | None = None) -> str:
    """The report's line on the radar density (``by_keep``: every density of the run, when several)."""
    from .density import percent

    line = (f"Radar points kept: {percent(keep)} of each scan (a seeded random subset per frame; every radar row, "
            "learned or not, reads the same points; the LiDAR is not thinned)." if keep < 1 else
            "Radar points kept: 100% (every point of each scan).")
    if by_keep:
        line += (" Tables below are at this density; the section *Radar density* has each of "
                 + ", ".join(percent(v["radar_keep"]) for v in by_keep.values()) + ".")
    return line


def density_markdown(by_keep: dict, has_iou: bool) -> str:
    """The report's *Radar density* section when several densities were scored: per density, the
    navigation table over the mean of the sequences and the acceptance table (empty for one)."""
    from .acceptance import acceptance_markdown
    from .density import percent
    from .navigation import NAV_METRICS
    from .report import metric_table

    if len(by_keep) < 2:
        return ""
    metrics = ("CD",) + NAV_METRICS + (("obs_gt_iou",) if has_iou else ())
    lines = ["## Radar density", "",
             "The same frames with a seeded random fraction of each radar scan's points kept (nested: the "
             "points of a smaller fraction are among those of a larger one); rows that read no radar are "
             "the same at every density.", ""]
    for k, r in by_keep.items():
        lines += [f"### Radar points kept: {percent(k)}", "", metric_table(r["mean"], metrics),
                  acceptance_markdown(r["acceptance"], f"Acceptance at {percent(k)}:")]
    return "\n".join(lines) + "\n"


def report_markdown(results: dict, methods: list[Method], frames: dict[str, int], has_iou: bool) -> str:
    from .baselines import METHODS, REFERENCES
    from .metrics import DEPTH_METRICS
    from .report import markdown_table

    lines = ["# rolls eval report", "",
             "UnO / 4D-Occ protocol (DESIGN.md section 6): rendered depth along the evaluation LiDAR rays "
             "from the LiDAR origin, occupancy >= 0.5; CD and NFCD in m^2, L2 in m, AR unitless; lower is "
             "better. Columns: sequence x metric, last group the mean over sequences; best in bold.", "",
             keep_line(results["radar_keep"], results.get("by_radar_keep")), "",
             markdown_table(results, DEPTH_METRICS)]
    if has_iou:
        lines += ["Occupancy IoU (voxels >= 0.5 vs `/eval/occupancy_gt`; higher is better):", "",
                  markdown_table(results, ("IoU",))]
    lines += [navigation_markdown(results, methods, has_iou)]
    lines += ["Frames per sequence: " + ", ".join(f"{s} {n}" for s, n in frames.items()), "", "Methods:", ""]
    for m in methods:
        if m.name in REFERENCES:
            desc = REFERENCES[m.name][2]
        elif m.name in METHODS:
            desc = METHODS[m.name].description
        elif m.info.get("stage") == "no_input":
            desc = f"`{m.info['model']}` on an empty scan (what it learned without reading its input)"
        else:
            desc = m.info.get("stage", "")
        src = f" (`{m.info['checkpoint']}`, {m.info['model_id']})" if "checkpoint" in m.info else ""
        lines.append(f"- `{m.name}`: {desc}; {m.input} input{src}")
    return "\n".join(lines) + "\n"


def evaluate(checkpoints: list[str], bags: list[str | Path], out: str | Path, methods: list[str] | None = None,
             preset: str = "simulator", eval_topic: str | None = None, stride: int = 1, max_frames: int = 0,
             device: str = "cpu", figures: bool = True, progress: bool = True, bev_band=None,
             label_table: str | None = None, elevation_smear_deg: float | None = None, sensor: str | None = None,
             radar_keep="1", scans: int | None = None, planar: bool = False, truth_ground: str = "terrain",
             ground_estimate: str | None = None, k_scan_references: bool = False,
             occlusion: str | None = None, saturated_reach: bool | None = None) -> dict:
    """Everything ``rolls eval`` does; returns the results dict written to ``metrics.json``.

    The navigation metrics use the field of view and obstacle band of the first learned model
    that runs through the Predictor (its checkpoint's inference settings), else the defaults;
    ``elevation_smear_deg``: the ``raw_radar_smear`` row's elevation uncertainty (degrees; None:
    :func:`~rolls_core.eval.baselines.smear_deg` of the sensor preset). ``radar_keep``: the
    radar densities (:func:`~rolls_core.eval.density.parse_keep`); the top-level ``sequences`` /
    ``mean`` / ``acceptance`` are the first one's, ``by_radar_keep`` holds each when several are given.
    ``scans``: K scans per learned model's input (None: the first checkpoint's recorded K, else 1;
    :func:`rolls_core.temporal.recorded_scans`); ``metrics.json`` gets ``scans``,
    ``dynamic_precision``, ``dynamic_recall`` (pooled over the bags) and
    ``ego_velocity_error_median`` (median of the bags'), per bag in ``temporal``.
    ``ground_estimate``: replaces the learned models' ``obstacle.ground_estimate`` (and so every
    row's band, :class:`~rolls_core.inference.ObstacleConfig`); None keeps the first model's.
    ``occlusion``: replaces their ``obstacle.occlusion`` the same way (``off``: cells behind a
    published obstacle keep their free value, as before the shadow rule).
    ``saturated_reach``: replaces their ``obstacle.saturated_reach`` (False: a scan that filled the
    radar's detection list keeps its free cells beyond the list's reach).
    ``k_scan_references``: the reference radar rows read the K-scan cloud too
    (``metrics.json["reference_scans"]``: K, else 1)."""
    import copy

    from ..config import from_dict, to_dict
    from ..data import LabelsConfig
    from ..errors import RollsError
    from ..grid import GridSpec
    from ..inference import FovConfig, ObstacleConfig
    from .acceptance import acceptance, acceptance_markdown
    from .baselines import smear_deg
    from .density import parse_keep
    from .metrics import DEPTH_METRICS
    from .navigation import NAV_METRICS
    from .report import build_results, write_atomic, write_metrics_json

    if stride < 1 or max_frames < 0:
        raise RollsError(f"--stride must be >= 1 and --max-frames >= 0, got {stride}, {max_frames}")
    if truth_ground not in TRUTH_GROUNDS:
        raise RollsError(f"--truth-ground must be one of {', '.join(TRUTH_GROUNDS)}, got {truth_ground!r}")
    keeps = parse_keep(radar_keep)
    data = {"preset": preset, **({"label_table": label_table} if label_table else {}),
            **({"sensor": sensor} if sensor else {})}
    cfg = from_dict(LabelsConfig, {"data": data}, "eval")  # the grid comes from the checkpoints, below
    if elevation_smear_deg is None:
        elevation_smear_deg = smear_deg(cfg.data.radar_sensor())
    if not 0.0 <= elevation_smear_deg <= 45.0:
        raise RollsError(f"--elevation-smear-deg must be in [0, 45], got {elevation_smear_deg:g}")
    out = Path(out)
    if out.exists() and not (out.is_dir() and ((out / "metrics.json").is_file() or not any(out.iterdir()))):
        raise RollsError(f"--out {out}: exists and is not an earlier rolls eval report; choose another folder")
    bag_paths = [Path(b) for b in bags]
    for b in bag_paths:
        if not b.exists():
            raise RollsError(f"--bag {b}: not found")
    loaded: list[Method] = []
    grid = None
    for spec in checkpoints:
        m = load_method(spec, device, grid)
        grid = grid or m.grid
        if any(x.name == m.name for x in loaded):
            raise RollsError(f"--checkpoint {spec}: a second {m.name!r} method; name them NAME=PATH")
        loaded.append(m)
    grid = grid or GridSpec()
    if methods:
        unknown = sorted(set(methods) - {m.name for m in loaded} - {"raw_radar"})
        if unknown:
            raise RollsError(f"--methods: {unknown} not given (have {[m.name for m in loaded] + ['raw_radar']})")
        loaded = [m for m in loaded if m.name in methods]
    overrides = {}
    if ground_estimate is not None:
        from ..frames import GROUND_ESTIMATES

        if ground_estimate not in GROUND_ESTIMATES:
            raise RollsError(f"--ground-estimate must be one of {', '.join(GROUND_ESTIMATES)}, got {ground_estimate!r}")
        overrides["ground_estimate"] = ground_estimate
    if occlusion is not None:
        from ..frames import OCCLUSIONS

        if occlusion not in OCCLUSIONS:
            raise RollsError(f"--occlusion must be one of {', '.join(OCCLUSIONS)}, got {occlusion!r}")
        overrides["occlusion"] = occlusion
    if saturated_reach is not None:
        overrides["saturated_reach"] = bool(saturated_reach)
    if overrides:
        from dataclasses import replace

        for m in loaded:
            if m.predictor is not None:
                m.predictor.obstacle = replace(m.predictor.obstacle, **overrides)
    first = next((m.predictor for m in loaded if m.predictor is not None), None)
    if scans is None:
        from ..temporal import recorded_scans

        scans = recorded_scans(first.ckpt) if first is not None else 1
    if not 1 <= scans <= 8:
        raise RollsError(f"--scans must be in 1..8, got {scans}")
    fov = copy.deepcopy(first.model_fov) if first is not None else FovConfig()
    obstacle = copy.deepcopy(first.obstacle) if first is not None else ObstacleConfig()
    all_methods = loaded + reference_methods(grid, elevation_smear_deg) + [no_input_method(m) for m in loaded]
    cfg = from_dict(LabelsConfig, {"data": data, "grid": grid.to_dict()}, "eval")
    per_keep = {k: {} for k in keeps}  # keep -> {seq: {method: summary}}
    figs, frames, gt_source, scenes, skipped, points = {}, {}, {}, {}, {}, {k: {} for k in keeps}
    temporal: dict[str, dict] = {}
    has_iou = False
    for seq, bag in zip(_sequence_names(bag_paths), bag_paths):
        gt_source[seq], scenes[seq], skipped[seq], counts, temporal[seq] = {}, {}, [], {}, {}
        sums, fig, n = evaluate_bag(bag, all_methods, cfg, eval_topic, stride, max_frames, progress, figures,
                                    gt_source[seq], fov, obstacle, scenes[seq], skipped[seq], keeps, counts,
                                    scans, planar, temporal[seq], truth_ground, k_scan_references)
        for k in keeps:
            per_keep[k][seq] = {name: fm.summary() for name, fm in sums[k].items()}
            points[k][seq] = counts[k]
        has_iou |= any("IoU" in s for s in per_keep[keeps[0]][seq].values())
        figs[seq], frames[seq] = fig, n
    metrics = DEPTH_METRICS + (("IoU",) if has_iou else ()) + NAV_METRICS + (("obs_gt_iou",) if has_iou else ())
    learned = [m.name for m in loaded]
    by_keep = {}
    for k in keeps:
        r = build_results(per_keep[k], metrics)
        by_keep[k] = {"radar_keep": k, **r, "acceptance": acceptance(r["mean"], learned)}
    results = dict(by_keep[keeps[0]])
    if len(keeps) > 1:
        results["by_radar_keep"] = {f"{k:g}": v for k, v in by_keep.items()}
    results["radar_points_per_frame"] = {f"{k:g}": v for k, v in points.items()}
    results.update(temporal_results(temporal, scans))
    results["reference_scans"] = scans if k_scan_references else 1
    results["methods"] = {m.name: m.info for m in all_methods}
    results["navigation"] = {"fov": to_dict(fov), "obstacle": to_dict(obstacle), "scenes": scenes,
                             "truth_ground": truth_ground}
    results["downstream"] = {m.name: m.downstream.summary() for m in all_methods
                             if m.downstream is not None and m.downstream.frames}
    results["frames"] = frames
    results["gt_source"] = gt_source
    results["skipped_clouds"] = {seq: lines for seq, lines in skipped.items() if lines}
    from ..atomic import atomic_dir
    from .downstream import downstream_markdown

    with atomic_dir(out) as tmp:
        write_metrics_json(tmp / "metrics.json", results)
        write_atomic(tmp / "report.md", report_markdown(results, all_methods, frames, has_iou)
                     + acceptance_markdown(results["acceptance"]) + density_markdown(by_keep, has_iou)
                     + downstream_markdown(results["downstream"]))
        if figures:
            write_figures(tmp / "figures", figs, all_methods, grid, tuple(bev_band) if bev_band else None)
    return results


def temporal_results(per_bag: dict[str, dict], scans: int) -> dict:
    """The top-level temporal figures of ``metrics.json``: ``scans``, ``dynamic_precision`` and
    ``dynamic_recall`` (pooled over the bags' points), ``ego_velocity_error_median`` (the median of
    the bags' medians), ``dynamic_truth`` (scans scored per truth, summed: ``objects``, the
    simulator's per-detection motion, or ``odometry``, :class:`~rolls_core.eval.dynamic.BagTemporal`),
    and ``temporal`` (per bag)."""
    import numpy as np

    from .dynamic import DynamicScore

    pooled = DynamicScore()
    for t in per_bag.values():
        pooled.tp, pooled.fp, pooled.fn = pooled.tp + t["dynamic_tp"], pooled.fp + t["dynamic_fp"], pooled.fn + t["dynamic_fn"]
    ego = [t["ego_velocity_error_median"] for t in per_bag.values() if math.isfinite(t["ego_velocity_error_median"])]
    summary = pooled.summary()
    truth: dict[str, int] = {}
    for t in per_bag.values():
        for k, n in t.get("dynamic_truth", {}).items():
            truth[k] = truth.get(k, 0) + n
    return {"scans": scans, "dynamic_precision": summary["dynamic_precision"],
            "dynamic_recall": summary["dynamic_recall"], "dynamic_truth": truth,
            "ego_velocity_error_median": float(np.median(ego)) if ego else float("nan"),
            "temporal": per_bag}


def run(args: argparse.Namespace) -> int:
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    results = evaluate(args.checkpoint, args.bag, args.out, args.methods, args.preset, args.eval_topic, args.stride,
                       args.max_frames, args.device, not args.no_figures, not args.quiet, args.bev_band,
                       args.label_table, args.elevation_smear_deg, args.sensor, args.radar_keep, args.scans,
                       args.planar, args.truth_ground, args.ground_estimate, args.k_scan_references,
                       args.occlusion, None if args.saturated_reach is None else args.saturated_reach == "on")
    shown = ("CD", "NFCD", "AR", "L2", "obs_iou", "obs_band_iou", "bev_obstacle_f1", "bev_obstacle_f1_near",
             "bev_free_recall", "bev_obstacle_called_free", "bev_obstacle_called_free_in_sight", "height_mae")
    for name, m in results["mean"].items():
        print(f"rolls eval: {name}: " + ", ".join(f"{k} {m[k]:.4f}" for k in shown
                                                  if isinstance(m.get(k), float) and math.isfinite(m[k])))
    for seq, lines in results.get("skipped_clouds", {}).items():
        for line in lines:
            print(f"rolls eval: {seq}: {line}")
    for name, tasks in results.get("downstream", {}).items():
        for task, sc in tasks.items():
            print(f"rolls eval: {name}: {task} mIoU {sc['miou']:.4f}, vehicle IoU {sc['vehicle_iou']:.4f} "
                  f"({sc['frames']} frames)")
    print(f"rolls eval: report {args.out}/report.md")
    return 0
