"""The simulation loop: world + ego + sensors -> a rosbag2 (DESIGN.md section 4).

Time base: LiDAR scan ``k`` at ``k / lidar.rate_hz``; radar scan ``m`` at
``radar.time_offset + m / radar.rate_hz`` (so the two are not simultaneous); ``/odom`` at
``ego.odom_rate_hz``; all within ``frames / lidar.rate_hz`` seconds from ``start_time_s``.
Each scan draws from its own random stream ``(seed, sensor, index)``, so a scan does not
depend on the others, and the same config gives byte-identical point data.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import RollsError
from ..grid import GridSpec
from .config import SimConfig
from .ego import EgoTrajectory, Rigid
from .groundtruth import occupancy_labels, occupancy_points
from .lidar import LidarScan, lidar_grid, simulate_lidar
from .presets import preset_radar_config, to_sensor_cloud
from .radar import GHOST, TARGET, RadarScan, simulate_radar
from .scenarios import EGO_START, make_world
from .world import moving_object_of

_EGO, _LIDAR, _RADAR = 2, 3, 4
# REP 105: the simulator's base_link already lies on the ground (z = ground height, z axis along the
# ground normal, see ego.py), so base_footprint -> base_link is the identity
BASE_FOOTPRINT = "base_footprint"
IDENTITY = Rigid(np.eye(3), np.zeros(3))


def _rng(seed: int, stream: int, index: int = 0) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, stream, index]))


@dataclass
class LidarFrame:
    stamp_ns: int
    scan: LidarScan
    occupancy: np.ndarray  # [X, Y, Z] uint8
    pose: Rigid  # lidar -> world


@dataclass
class RadarFrame:
    stamp_ns: int
    scan: RadarScan
    pose: Rigid  # radar -> world
    truth_speed: np.ndarray | None = None  # [N] float32 m/s: radar_truth_speed


# the per-detection motion truth of /radar/points (the same stamp, row for row): one float32 field
RADAR_MOTION_DTYPE = np.dtype([("speed", "<f4")])


def radar_owner(scene, scan: RadarScan, pose: Rigid) -> np.ndarray:
    """``[N]`` int64: the moving primitive of ``scene`` behind each detection of ``scan`` (radar
    pose ``pose`` in the world): a direct return (TARGET) whose noise-free position lies on it
    (:func:`~rolls_core.sim.world.moving_object_of`); -1 for static returns, ghosts and clutter."""
    owner = moving_object_of(scene, pose.apply(scan.true_xyz))
    owner[scan.kind != TARGET] = -1
    return owner


def radar_truth_speed(scene, scan: RadarScan, pose: Rigid) -> np.ndarray:
    """``[N]`` float32 speed (m/s) of the moving object behind each detection (:func:`radar_owner`),
    0 for static returns, ghosts and clutter."""
    owner = radar_owner(scene, scan, pose)
    return np.where(owner >= 0, np.linalg.norm(scene.velocity[np.maximum(owner, 0)], axis=1), 0.0).astype(np.float32)


class Simulator:
    """One configured world with its ego and sensors; frames are computed on demand."""

    def __init__(self, cfg: SimConfig, grid: GridSpec | None = None):
        cfg.validate()
        self.cfg = cfg
        self.duration = cfg.frames / cfg.lidar.rate_hz
        self.world = make_world(cfg.scenario, cfg.seed, cfg.ego.max_speed * self.duration, cfg.moving_objects)
        self.ego = EgoTrajectory(self.world, cfg.ego, _rng(cfg.seed, _EGO), s0=EGO_START[cfg.scenario])
        self.base_lidar = Rigid.from_extrinsic(cfg.lidar_extrinsic)
        self.base_radar = Rigid.from_extrinsic(cfg.radar_extrinsic)
        self.radar = preset_radar_config(cfg.radar_preset, cfg.radar)  # the radar actually simulated
        self.lidar_rays = lidar_grid(cfg.lidar)
        self.grid = grid or GridSpec()
        if self.grid.frame_id not in (BASE_FOOTPRINT, "base_link", "lidar"):
            raise RollsError(f"simulator grid: frame_id must be {BASE_FOOTPRINT}, base_link or lidar, "
                             f"got {self.grid.frame_id!r}")
        # the ground truth's grid sits at the pose of its frame: the ego (base_link on the ground) or the LiDAR
        self.base_grid = self.base_lidar if self.grid.frame_id == "lidar" else IDENTITY
        self.weather = cfg.weather_params()
        self.start_ns = int(round(cfg.start_time_s * 1e9))

    def stamp(self, t: float) -> int:
        return self.start_ns + int(round(t * 1e9))

    def lidar_times(self) -> np.ndarray:
        return np.arange(self.cfg.frames) / self.cfg.lidar.rate_hz

    def radar_times(self) -> np.ndarray:
        r = self.radar
        n = int(np.ceil((self.duration - r.time_offset) * r.rate_hz))
        t = r.time_offset + np.arange(max(n, 0)) / r.rate_hz
        return t[t < self.duration]

    def odom_times(self) -> np.ndarray:
        return np.arange(int(np.ceil(self.duration * self.cfg.ego.odom_rate_hz))) / self.cfg.ego.odom_rate_hz

    def lidar_frame(self, k: int, with_occupancy: bool = True) -> LidarFrame:
        t = float(self.lidar_times()[k])
        state = self.ego.state(t)
        pose = state.pose @ self.base_lidar
        scene = self.world.snapshot(t)
        scan = simulate_lidar(scene, pose.trans, pose.rot, self.cfg.lidar, self.lidar_rays, self.weather,
                              _rng(self.cfg.seed, _LIDAR, k))
        # the ground truth's grid sits at the pose of its frame: the ego (base_link on the ground) or the LiDAR
        grid_pose = state.pose @ self.base_grid
        occ = occupancy_labels(scene, grid_pose.trans, grid_pose.rot, self.grid) if with_occupancy else None
        return LidarFrame(self.stamp(t), scan, occ, pose)

    def radar_frame(self, m: int) -> RadarFrame:
        t = float(self.radar_times()[m])
        state = self.ego.state(t)
        pose = state.pose @ self.base_radar
        v_radar = state.point_velocity(pose.trans - state.pose.trans)
        scene = self.world.snapshot(t)
        scan = simulate_radar(scene, pose.trans, pose.rot, v_radar, self.radar, self.weather[3],
                              _rng(self.cfg.seed, _RADAR, m))
        return RadarFrame(self.stamp(t), scan, pose, radar_truth_speed(scene, scan, pose))


_WORKER_SIM: Simulator | None = None


def _worker_init(cfg: SimConfig) -> None:
    global _WORKER_SIM
    _WORKER_SIM = Simulator(cfg)


def _frame(sim: Simulator, kind: int, i: int):
    """One sensor frame as plain arrays (cheap to send between processes)."""
    if kind == 1:
        fr = sim.lidar_frame(i)
        return fr.stamp_ns, fr.scan, occupancy_points(fr.occupancy, sim.grid), fr.pose
    fr = sim.radar_frame(i)
    return fr.stamp_ns, fr.scan, fr.truth_speed, fr.pose


def _worker_frame(kind: int, i: int):
    return _frame(_WORKER_SIM, kind, i)


def _frames(sim: Simulator, tasks: list[tuple[int, int]], workers: int):
    """Yield ``_frame`` results in task order, computed in ``workers`` processes (frames are
    independent: each has its own random stream), at most ``2 * workers`` frames ahead."""
    if workers <= 1:
        for kind, i in tasks:
            yield _frame(sim, kind, i)
        return
    import multiprocessing as mp
    from collections import deque
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                             initargs=(sim.cfg,)) as pool:
        pending: deque = deque()
        it = iter(tasks)
        for task in it:
            pending.append(pool.submit(_worker_frame, *task))
            if len(pending) >= 2 * workers:
                break
        while pending:
            result = pending.popleft().result()
            nxt = next(it, None)
            if nxt is not None:
                pending.append(pool.submit(_worker_frame, *nxt))
            yield result


def simulate_bag(cfg: SimConfig, out_path: str | Path, storage: str = "mcap", progress: bool = True,
                 preview: str | Path | None = None, workers: int = 1) -> dict:
    """Simulate ``cfg`` into a rosbag2 at ``out_path`` (written under a temporary name, then
    renamed) with the topics of DESIGN.md section 4; optionally draw a BEV preview PNG of the
    middle frame. ``workers > 1`` computes frames in that many processes (same bytes as one).
    Returns a JSON-able summary (counts, mean points per scan, timing)."""
    from tqdm import tqdm

    from .bag import BagWriter

    t_start = time.perf_counter()
    sim = Simulator(cfg)
    events = [(t, 0, i) for i, t in enumerate(sim.odom_times())]
    events += [(t, 1, i) for i, t in enumerate(sim.lidar_times())]
    events += [(t, 2, i) for i, t in enumerate(sim.radar_times())]
    events.sort()
    writer = BagWriter(Path(out_path), storage)
    if cfg.radar_preset != "default":  # the bag names its radar for the readers (data.sensor)
        writer.set_radar_sensor(cfg.radar_preset)
    mid = cfg.frames // 2
    t_mid = float(sim.lidar_times()[mid])
    keep_preview: dict = {}
    n_lidar, n_clean, n_radar, n_ghost, n_occ = [], [], [], 0, []
    try:
        writer.write("/tf_static", writer.tf_static({("base_link", "lidar"): sim.base_lidar,
                                                     ("base_link", "radar"): sim.base_radar,
                                                     (BASE_FOOTPRINT, "base_link"): IDENTITY}, sim.start_ns),
                     sim.start_ns)
        bar = tqdm(total=cfg.frames, desc=f"simulate {cfg.scenario}/{cfg.weather}", unit="frame",
                   disable=not progress, leave=False)
        frames = _frames(sim, [(k, i) for _, k, i in events if k != 0], workers)
        for t, kind, i in events:
            if kind == 0:
                stamp = sim.stamp(t)
                writer.write("/odom", writer.odometry(sim.ego.state(t), stamp), stamp)
                continue
            stamp, scan, gt, pose = next(frames)  # gt: the occupancy truth (LiDAR), the motion truth (radar)
            if kind == 1:
                writer.write("/lidar/points", writer.cloud(scan.weather, stamp, "lidar"), stamp)
                writer.write("/lidar/points_clean", writer.cloud(scan.clean, stamp, "lidar"), stamp)
                writer.write("/eval/occupancy_gt", writer.cloud(gt, stamp, sim.grid.frame_id), stamp)
                n_lidar.append(len(scan.weather))
                n_clean.append(len(scan.clean))
                n_occ.append(len(gt))
                if i == mid:
                    keep_preview.update(lidar=(scan, pose), gt=gt)
                bar.update(1)
            else:
                writer.write("/radar/points", writer.cloud(to_sensor_cloud(scan.points, cfg.radar_preset), stamp,
                                                           "radar"), stamp)
                motion = np.zeros(len(gt), RADAR_MOTION_DTYPE)
                motion["speed"] = gt
                writer.write("/eval/radar_motion", writer.cloud(motion, stamp, "radar"), stamp)
                n_radar.append(len(scan.points))
                n_ghost += int(np.count_nonzero(scan.kind == GHOST))
                best = keep_preview.get("radar")
                if best is None or abs(t - t_mid) < abs(best[0] - t_mid):
                    keep_preview["radar"] = (t, scan, pose)
        bar.close()
        counts = dict(writer.counts)
        bag = writer.commit()
    except BaseException:
        writer.abort()
        raise
    wall = time.perf_counter() - t_start
    radar = np.asarray(n_radar) if n_radar else np.zeros(1)
    summary = {
        "bag": str(bag), "storage": storage, "scenario": cfg.scenario, "weather": cfg.weather, "seed": cfg.seed,
        "frames": cfg.frames, "radar_preset": cfg.radar_preset, "radar_scans": len(n_radar),
        "duration_s": sim.duration, "messages": counts,
        "lidar_points_mean": float(np.mean(n_lidar)), "lidar_clean_points_mean": float(np.mean(n_clean)),
        "radar_points_mean": float(radar.mean()), "radar_points_min": int(radar.min()),
        "radar_points_max": int(radar.max()), "radar_points_p50": float(np.median(radar)),
        "radar_ghost_fraction": float(n_ghost / max(int(radar.sum()), 1)),
        "occupied_voxels_mean": float(np.mean(n_occ)), "wall_s": wall, "frames_per_s": cfg.frames / wall,
        "workers": workers,
    }
    if preview is not None and "radar" in keep_preview:
        from .preview import draw_preview

        lidar_scan, lidar_pose = keep_preview["lidar"]
        _, radar_scan, radar_pose = keep_preview["radar"]
        grid_pose = lidar_pose @ sim.base_lidar.inverse() @ sim.base_grid
        grid_from_radar = grid_pose.inverse() @ radar_pose  # the ego moved between the two stamps
        radar_xyz = grid_from_radar.apply(np.column_stack([radar_scan.points[c] for c in "xyz"]).astype(np.float64))
        lidar_pts = lidar_scan.weather.copy()
        lidar_xyz = (grid_pose.inverse() @ lidar_pose).apply(np.column_stack([lidar_pts[c] for c in "xyz"]))
        for axis, c in enumerate("xyz"):
            lidar_pts[c] = lidar_xyz[:, axis]
        title = f"{cfg.scenario} / {cfg.weather} / seed {cfg.seed}, frame {mid}"
        summary["preview"] = str(draw_preview(Path(preview), lidar_pts, radar_xyz, radar_scan.points,
                                              keep_preview["gt"], sim.grid, title))
    return summary


def load_sim_config(path: str | Path | None, overrides: list[str] | None = None) -> SimConfig:
    """A :class:`SimConfig` from YAML (or defaults) plus ``key.path=value`` overrides."""
    from ..config import load_config

    return load_config(SimConfig, path, overrides)
