"""Simulator models: ray casting, LiDAR geometry and labels, radar statistics, weather.

Geometry is checked against signed distance functions written here, independently of the
simulator's ray caster; statistics against the configured model parameters.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from rolls_core.config import from_dict
from rolls_core.errors import RollsError
from rolls_core.sim import LidarConfig, RadarConfig, SimConfig, Simulator
from rolls_core.sim.lidar import detection_probability, extinction, lidar_grid, simulate_lidar
from rolls_core.sim.radar import CLUTTER, GHOST, TARGET, simulate_radar
from rolls_core.sim.raycast import GROUND_ID, RayGrid, cast
from rolls_core.sim.world import BUILDING, GROUND, POLE, VEGETATION, Ground, Path, WorldBuilder

SMALL_LIDAR = LidarConfig(beams=32, azimuth_steps=256)


# ---- independent surface distances ----------------------------------------------------------
def surface_distance(scene, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[N, K+1]`` |distance| from points ``p [N, 3]`` (world) to every primitive surface and,
    in the last column, to the ground; plus ``[K+1]`` labels."""
    nb, nc, ne = scene.counts
    cols = []
    if nb:  # oriented boxes: exact SDF
        c, s = np.cos(scene.box_yaw), np.sin(scene.box_yaw)
        q = p[:, None, :] - scene.box_center[None]
        ql = np.stack([c * q[..., 0] + s * q[..., 1], -s * q[..., 0] + c * q[..., 1], q[..., 2]], axis=-1)
        dq = np.abs(ql) - scene.box_half[None]
        sdf = np.linalg.norm(np.maximum(dq, 0), axis=-1) + np.minimum(dq.max(axis=-1), 0)
        cols.append(np.abs(sdf))
    if nc:  # capped vertical cylinders: exact SDF
        rho = np.linalg.norm(p[:, None, :2] - scene.cyl_xy[None], axis=-1)
        zc = scene.cyl_z.mean(axis=1)
        hz = 0.5 * (scene.cyl_z[:, 1] - scene.cyl_z[:, 0])
        d = np.stack([rho - scene.cyl_r[None], np.abs(p[:, None, 2] - zc[None]) - hz[None]], axis=-1)
        sdf = np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(axis=-1), 0)
        cols.append(np.abs(sdf))
    if ne:  # ellipsoids: first-order distance f / |grad f|, f = |q / a| - 1
        q = (p[:, None, :] - scene.ell_center[None]) / scene.ell_axes[None]
        k = np.linalg.norm(q, axis=-1)
        grad = np.linalg.norm(q / scene.ell_axes[None] / np.maximum(k, 1e-9)[..., None], axis=-1)
        cols.append(np.abs(k - 1) / grad)
    gx, gy = scene.ground.gradient(p[:, 0], p[:, 1])
    cols.append((np.abs(p[:, 2] - scene.ground.height(p[:, 0], p[:, 1])) / np.sqrt(1 + gx ** 2 + gy ** 2))[:, None])
    return np.concatenate(cols, axis=1), np.concatenate([scene.label, [GROUND]])


def lidar_world_points(sim: Simulator, k: int, cloud: str = "clean"):
    fr = sim.lidar_frame(k, with_occupancy=False)
    pts = getattr(fr.scan, cloud)
    xyz = np.column_stack([pts["x"], pts["y"], pts["z"]]).astype(np.float64)
    return fr, pts, fr.pose.apply(xyz), sim.world.snapshot(float(sim.lidar_times()[k]))


# ---- ray casting on geometry a person can check --------------------------------------------
def tiny_world(with_hedge: bool = False):
    """Flat ground z = 0, a 20 m wide wall 20 m ahead (x 20..20.5), a pole at (10, 5), a canopy
    at (10, -5); optionally a radar-penetrable, LiDAR-opaque hedge at x = 10 in front of the wall."""
    b = WorldBuilder(Ground(), Path(np.array([[-50.0, 0.0], [100.0, 0.0]])), 0.0)
    b.boxes([[20.25, 0.0]], [0.25, 10.0, 4.0], 0.0, BUILDING, facade=True)
    b.cylinders([[10.0, 5.0]], 6.0, 0.15, POLE)
    b.ellipsoids([[10.0, -5.0, 4.0]], [2.0, 2.0, 1.5], VEGETATION)
    if with_hedge:
        b.boxes([[10.0, 0.0]], [0.4, 3.0, 1.2], 0.0, VEGETATION, radar_loss_db=4.0)
    return b.build("tiny")


def test_cast_hits_known_distances():
    scene = tiny_world().snapshot(0.0)
    origin = np.array([0.0, 0.0, 2.0])
    # rays: level ahead (wall at 20 m), down 45 deg (ground at 2 sqrt 2), towards the pole centre
    el = np.array([-np.pi / 4, 0.0])
    az = np.array([0.0, math.atan2(5.0, 10.0)])
    grid = RayGrid(el, az, False)
    h = cast(scene, origin, np.eye(3), grid, 0.3, 120.0)
    t = dict(zip(h.ray.tolist(), h.t.tolist()))
    prim = dict(zip(h.ray.tolist(), h.prim.tolist()))
    assert t[2] == pytest.approx(20.0, abs=1e-9)  # el 0, az 0 -> wall face at x = 20
    assert t[0] == pytest.approx(2 * math.sqrt(2), abs=1e-6) and prim[0] == GROUND_ID
    assert t[3] == pytest.approx(math.hypot(10, 5) - 0.15, abs=1e-9)  # pole surface
    assert scene.label[prim[3]] == POLE


def test_cast_ground_on_slope_and_hill():
    ground = Ground(0.0, (0.05, 0.0), np.array([[1.5, 2 * np.pi / 80, 0.0, 0.3]]))
    scene = WorldBuilder(ground, Path(np.array([[0.0, 0.0], [1.0, 0.0]])), 0.0).build("g").snapshot(0)
    origin = np.array([0.0, 0.0, float(ground.height(np.array([0.0]), np.array([0.0]))[0]) + 1.8])
    grid = lidar_grid(LidarConfig(beams=64, azimuth_steps=128))
    h = cast(scene, origin, np.eye(3), grid, 0.3, 120.0)
    p = origin + h.t[:, None] * (grid.directions[h.ray])
    assert np.all(h.prim == GROUND_ID) and len(h.t) > 2000
    np.testing.assert_allclose(p[:, 2], ground.height(p[:, 0], p[:, 1]), atol=1e-6)
    # first crossing: no ground above the ray between the sensor and the hit, up to the crest
    # the bracket sampling may skip (1/12 wavelength spacing: 1.5 m (1 - cos 15 deg) = 5 cm)
    frac = np.linspace(0.02, 0.98, 60)
    q = origin + (h.t[:, None, None] * frac[None, :, None]) * grid.directions[h.ray][:, None, :]
    above = q[..., 2] - ground.height(q[..., 0], q[..., 1])
    assert above.min() > -0.052
    assert np.mean(above.min(axis=1) < -1e-6) < 0.01


# ---- LiDAR ---------------------------------------------------------------------------------
@pytest.mark.parametrize("scenario", ["urban", "loop", "rural"])
def test_lidar_points_lie_on_their_primitive_surface_noise_free(scenario):
    cfg = SimConfig(scenario=scenario, frames=2, seed=3,
                    lidar=LidarConfig(beams=32, azimuth_steps=256, range_noise=0.0))
    sim = Simulator(cfg)
    fr, pts, p_w, scene = lidar_world_points(sim, 1)
    assert len(pts) > 2000
    dist, labels = surface_distance(scene, p_w)
    assert dist.min(axis=1).max() < 1e-4
    # the point's label is the class of a surface it lies on
    on = dist < 1e-4
    assert np.all(np.any(on & (labels[None, :] == pts["label"][:, None]), axis=1))
    assert set(np.unique(pts["label"])) >= {GROUND, BUILDING, VEGETATION}


def test_lidar_noise_and_range_limits():
    cfg = SimConfig(scenario="urban", frames=2, seed=4, lidar=LidarConfig(beams=32, azimuth_steps=256, max_range=30.0))
    sim = Simulator(cfg)
    fr, pts, p_w, scene = lidar_world_points(sim, 0)
    r = np.linalg.norm(np.column_stack([pts["x"], pts["y"], pts["z"]]), axis=1)
    assert r.max() <= 30.0 and r.max() > 25.0 and r.min() >= cfg.lidar.min_range
    dist, labels = surface_distance(scene, p_w)
    assert dist.min(axis=1).max() < 5 * cfg.lidar.range_noise  # 5 sigma along the ray
    # range error = measured - true range along the ray: std is the configured 2 cm
    err = r - fr.scan.clean_range_true
    assert np.std(err) == pytest.approx(cfg.lidar.range_noise, rel=0.1)
    assert abs(np.mean(err)) < 3 * cfg.lidar.range_noise / np.sqrt(len(err))
    assert np.all(np.diff(pts["ring"].astype(int)) >= 0) and pts["ring"].max() < 32


def test_lidar_wall_occludes_and_porous_canopy_lets_rays_through():
    world = tiny_world(with_hedge=True)
    scene = world.snapshot(0)
    cfg = LidarConfig(beams=64, azimuth_steps=512, range_noise=0.0, dropout=0.0)
    scan = simulate_lidar(scene, np.array([0.0, 0.0, 1.0]), np.eye(3), cfg, lidar_grid(cfg),
                          SimConfig().weather_params(), np.random.default_rng(0))
    p = scan.clean
    # the LiDAR-opaque hedge (x 9.6..10.4, |y| < 3, z < 2.4) hides the wall behind it
    behind = (np.abs(p["y"]) < 2.0) & (p["z"] > -0.5) & (p["z"] < 0.8)
    assert np.all(p["x"][behind] < 10.5) and np.any(behind)
    assert np.all(p["label"][behind] == VEGETATION)


# ---- radar ---------------------------------------------------------------------------------
def radar_scans(scenario="loop", n=6, **kw):
    cfg = SimConfig(scenario=scenario, frames=10, seed=5, **kw)
    sim = Simulator(cfg)
    return sim, [sim.radar_frame(m) for m in range(n)]


def test_radar_measurement_noise_matches_config():
    sim, frames = radar_scans()
    cfg = sim.cfg.radar
    d_el, d_az, d_r = [], [], []
    for fr in frames:
        s = fr.scan
        t = s.kind == TARGET
        m = np.column_stack([s.points[c] for c in "xyz"]).astype(np.float64)[t]
        g = s.true_xyz[t]
        r_m, r_g = np.linalg.norm(m, axis=1), np.linalg.norm(g, axis=1)
        d_r.append(r_m - r_g)
        d_el.append(np.arcsin(m[:, 2] / r_m) - np.arcsin(g[:, 2] / r_g))
        d_az.append(np.angle(np.exp(1j * (np.arctan2(m[:, 1], m[:, 0]) - np.arctan2(g[:, 1], g[:, 0])))))
    d_el, d_az, d_r = (np.concatenate(v) for v in (d_el, d_az, d_r))
    assert len(d_el) > 2000
    assert np.degrees(np.std(d_el)) == pytest.approx(cfg.elevation_noise_deg, rel=0.08)
    assert np.degrees(np.std(d_az)) == pytest.approx(cfg.azimuth_noise_deg, rel=0.08)
    assert np.std(d_r) == pytest.approx(cfg.range_noise, rel=0.08)


@pytest.mark.parametrize("scenario", ["urban", "loop", "rural"])
def test_radar_points_per_scan_in_range(scenario):
    _, frames = radar_scans(scenario, n=3)
    for fr in frames:
        assert 300 <= len(fr.scan.points) <= 3000
        az = np.degrees(np.arctan2(fr.scan.points["y"], fr.scan.points["x"]))
        assert np.percentile(np.abs(az), 99) < 56.0 + 2.0


def test_radar_ghost_and_clutter_rates():
    sim, frames = radar_scans(n=10, radar=RadarConfig(ghost_rate=0.05))
    kinds = np.concatenate([fr.scan.kind for fr in frames])
    real = np.count_nonzero(kinds != CLUTTER)
    ghosts = np.count_nonzero(kinds == GHOST)
    p = 0.05
    assert abs(ghosts / real - p) < 4 * math.sqrt(p * (1 - p) / real)
    clutter = np.count_nonzero(kinds == CLUTTER)
    lam = sim.cfg.radar.clutter_per_scan * len(frames)
    assert abs(clutter - lam) < 4 * math.sqrt(lam)


def test_radar_ghosts_mirror_across_the_facade():
    world = tiny_world(with_hedge=True)
    scene = world.snapshot(0)
    cfg = RadarConfig(ghost_rate=0.2, clutter_per_scan=0.0)
    s = simulate_radar(scene, np.array([0.0, 0.0, 0.8]), np.eye(3), np.zeros(3), cfg, 0.0, np.random.default_rng(1))
    g = s.true_xyz[s.kind == GHOST]
    assert len(g) > 10
    # ghosts of objects in front of the wall face (x = 20) appear behind it (x' = 40 - x),
    # or, where the bounce point would miss the wall, below the ground
    behind = g[:, 0] > 20.0
    below = g[:, 2] < -0.8
    assert np.all(behind | below) and behind.any()


def test_radar_sees_through_vegetation_lidar_does_not():
    world = tiny_world(with_hedge=True)
    scene = world.snapshot(0)
    cfg = RadarConfig(ghost_rate=0.0, clutter_per_scan=0.0)
    wall_hits = 0
    for seed in range(3):
        s = simulate_radar(scene, np.array([0.0, 0.0, 0.8]), np.eye(3), np.zeros(3), cfg, 0.0,
                           np.random.default_rng(seed))
        t = s.true_xyz
        hidden = (np.abs(t[:, 1]) < 2.0) & (t[:, 2] < 0.8) & (t[:, 2] > -0.5)
        wall_hits += np.count_nonzero(hidden & (np.abs(t[:, 0] - 20.0) < 1e-6) & (s.label == BUILDING))
    assert wall_hits > 0


def test_static_scene_doppler_is_minus_ego_velocity_on_the_ray():
    cfg = SimConfig(scenario="urban", frames=10, seed=6, moving_objects=False)
    sim = Simulator(cfg)
    res_true, res_meas = [], []
    for m in range(4):
        fr = sim.radar_frame(m)
        t = float(sim.radar_times()[m])
        state = sim.ego.state(t)
        v_radar = fr.pose.rot.T @ state.point_velocity(fr.pose.trans - state.pose.trans)  # radar frame
        assert 5.0 <= state.speed <= 12.0
        s = fr.scan
        keep = s.kind != CLUTTER
        u_true = s.true_xyz[keep] / np.linalg.norm(s.true_xyz[keep], axis=1, keepdims=True)
        m_xyz = np.column_stack([s.points[c] for c in "xyz"]).astype(np.float64)[keep]
        u_meas = m_xyz / np.linalg.norm(m_xyz, axis=1, keepdims=True)
        dop = s.points["doppler"][keep].astype(np.float64)
        res_true.append(dop - (-(u_true @ v_radar)))
        ghost = s.kind[keep] == GHOST
        res_meas.append((dop - (-(u_meas @ v_radar)))[~ghost])
    res_true = np.concatenate(res_true)
    res_meas = np.concatenate(res_meas)
    targets_and_ghosts = len(res_true)
    assert targets_and_ghosts > 1000
    # ghosts keep the Doppler of their source, so compare targets exactly and all loosely
    assert np.std(res_meas) < 0.35  # 0.1 m/s noise + direction noise (v sin 1.5 deg)
    assert np.median(np.abs(res_true)) < 0.2


def test_moving_objects_have_their_own_doppler():
    cfg = SimConfig(scenario="urban", frames=10, seed=6)
    sim = Simulator(cfg)
    fr = sim.radar_frame(2)
    t = float(sim.radar_times()[2])
    state = sim.ego.state(t)
    v_radar = fr.pose.rot.T @ state.point_velocity(fr.pose.trans - state.pose.trans)
    s = fr.scan
    tg = s.kind == TARGET
    u = s.true_xyz[tg] / np.linalg.norm(s.true_xyz[tg], axis=1, keepdims=True)
    static_pred = -(u @ v_radar)
    off = np.abs(s.true_doppler[tg] - static_pred) > 2.0  # oncoming / overtaking traffic
    assert off.sum() > 10
    assert set(np.unique(s.label[tg][off])) <= {3, 4}  # only vehicles and pedestrians move


# ---- weather -------------------------------------------------------------------------------
def test_fog_limits_lidar_range_and_leaves_radar_almost_untouched():
    common = dict(scenario="urban", frames=4, seed=7, lidar=SMALL_LIDAR)
    clear, fog = Simulator(SimConfig(weather="clear", **common)), Simulator(SimConfig(weather="fog", **common))
    vis = fog.weather[0]
    for k in range(2):
        a, b = clear.lidar_frame(k, False).scan, fog.lidar_frame(k, False).scan
        assert np.array_equal(a.clean, b.clean)  # the clean scan does not depend on the weather
        assert np.array_equal(a.weather, a.clean)
        rc = np.linalg.norm(np.column_stack([a.clean[c] for c in "xyz"]), axis=1)
        wb = b.weather[~b.weather_backscatter]
        rw = np.linalg.norm(np.column_stack([wb[c] for c in "xyz"]), axis=1)
        beyond = b.clean_range_true > vis
        # each return survives with P(weather) / P(clear) (same uniform draw): the configured amount
        p_keep = detection_probability(b.clean_margin_weather_db, 1.0) / detection_probability(b.clean_margin_db, 1.0)
        expected = p_keep[beyond].sum()
        kept = np.count_nonzero(rw > vis)
        assert np.count_nonzero(rc > vis) > 300
        assert abs(kept - expected) <= 4 * math.sqrt(expected) + 3
        assert kept < 0.05 * np.count_nonzero(rc > vis)  # fog at 40 m visibility: > 95 % lost
        # extinction: -8.69 alpha r dB on every return, alpha = 3.912 / visibility
        np.testing.assert_allclose(b.clean_margin_db - b.clean_margin_weather_db,
                                   20 / math.log(10) * extinction(vis) * b.clean_range_true, rtol=1e-9)
        # backscatter: unlabeled returns near the sensor with low intensity
        bs = b.weather[b.weather_backscatter]
        rb = np.linalg.norm(np.column_stack([bs[c] for c in "xyz"]), axis=1)
        assert len(bs) > 50 and np.all(bs["label"] == 0) and np.median(rb) < 5.0 and bs["intensity"].max() <= 6.0
    for m in range(3):
        na, nb = len(clear.radar_frame(m).scan.points), len(fog.radar_frame(m).scan.points)
        assert abs(nb - na) < 0.1 * na


def test_config_loading_and_validation():
    cfg = from_dict(SimConfig, {"scenario": "rural", "weather": "smoke", "frames": 3,
                                "lidar": {"beams": 16}, "radar": {"ghost_rate": 0.05}})
    assert cfg.lidar.beams == 16 and cfg.radar.ghost_rate == 0.05 and cfg.weather_params()[0] == 20.0
    with pytest.raises(RollsError, match="scenario"):
        from_dict(SimConfig, {"scenario": "moon"})
    with pytest.raises(RollsError, match="unknown key"):
        from_dict(SimConfig, {"lidar": {"beamz": 3}})
    with pytest.raises(RollsError, match="max_range"):
        from_dict(SimConfig, {"lidar": {"min_range": 5.0, "max_range": 1.0}})


# ---- ground truth --------------------------------------------------------------------------
def test_occupancy_ground_truth_by_hand():
    from rolls_core.grid import GridSpec
    from rolls_core.sim.groundtruth import occupancy_labels, occupancy_points

    b = WorldBuilder(Ground(), Path(np.array([[-50.0, 0.0], [100.0, 0.0]])), 0.0)
    b.boxes([[20.3, 0.0]], [0.2, 1.9, 1.0], 0.0, BUILDING)  # x 20.1..20.5, |y| <= 1.9, z 0..2
    b.cylinders([[10.0, 5.0]], 6.0, 0.15, POLE)
    scene = b.build("gt").snapshot(0.0)
    grid = GridSpec(z_range=(-3.0, 3.0), frame_id="lidar", ground_aligned=False)
    # a LiDAR-frame grid 1.7 m above flat ground: voxel centres at world z = -1.1 + 0.4 k
    occ = occupancy_labels(scene, np.array([0.0, 0.0, 1.7]), np.eye(3), grid)
    assert occ.shape == grid.shape
    ground = np.argwhere(occ == GROUND)
    assert set(ground[:, 2]) == {3}  # the one layer whose centre (z = 0.1) is within 0.2 m of z = 0
    wall = np.argwhere(occ == BUILDING)
    # centres within the wall grown by 0.2 m: x in {20.2, 20.6}, |y| <= 2.1 -> -1.8 .. 1.8, z 0.1 .. 2.1
    xs = grid.index_to_center(wall)
    assert set(np.round(xs[:, 0], 3)) == {20.2, 20.6}
    assert set(np.round(xs[:, 1], 3)) == set(np.round(np.arange(-1.8, 1.81, 0.4), 3))
    assert len(wall) == 2 * 10 * 6
    assert set(np.round(xs[:, 2] + 1.7, 3)) == {0.1, 0.5, 0.9, 1.3, 1.7, 2.1}
    pole = grid.index_to_center(np.argwhere(occ == POLE))
    # pole (10, 5) r 0.15 grown to 0.35: centres (9.8, 5.0) and (10.2, 5.0), up to the grid top
    assert set(map(tuple, np.round(pole[:, :2], 3))) == {(9.8, 5.0), (10.2, 5.0)}
    assert len(pole) == 2 * 12  # z from 0.1 (the ground layer goes to the pole: rarer class wins) to 4.5
    pts = occupancy_points(occ, grid)
    assert len(pts) == np.count_nonzero(occ) and set(np.unique(pts["label"])) == {GROUND, BUILDING, POLE}


def test_radar_power_follows_the_radar_equation():
    # the tiny world's wall face at x = 20 m, seen at normal incidence from (0, 0, 0.8):
    # power = 50 + sigma0(building) - 8 dB + 1.5 * 10 log10(cos ~1) - 20 log10(20) = 15.98 dB
    scene = tiny_world().snapshot(0)
    cfg = RadarConfig(ghost_rate=0.0, clutter_per_scan=0.0, power_noise_db=0.5)
    p, r = [], []
    for seed in range(4):
        s = simulate_radar(scene, np.array([0.0, 0.0, 0.8]), np.eye(3), np.zeros(3), cfg, 0.0,
                           np.random.default_rng(seed))
        t = s.true_xyz
        face = (np.abs(t[:, 0] - 20.0) < 1e-6) & (np.abs(t[:, 1]) < 1.0) & (np.abs(t[:, 2]) < 1.0)
        p.append(s.points["power"][face])
        r.append(np.linalg.norm(t[face], axis=1))
    p, r = np.concatenate(p), np.concatenate(r)
    assert len(p) > 20
    expected = 50.0 - 8.0 - 20 * np.log10(r)  # cos within 3 deg of normal: < 0.01 dB
    assert np.mean(p - expected) == pytest.approx(0.0, abs=0.3)


@pytest.mark.parametrize("scenario", ["urban", "rural"])
def test_longer_run_same_seed_same_start(scenario):
    short = Simulator(SimConfig(scenario=scenario, frames=4, seed=8, lidar=SMALL_LIDAR))
    long = Simulator(SimConfig(scenario=scenario, frames=400, seed=8, lidar=SMALL_LIDAR))
    assert long.world.base.num_primitives > short.world.base.num_primitives  # more road ...
    a, b = short.lidar_frame(2), long.lidar_frame(2)  # ... but the same world where they overlap
    assert np.array_equal(a.scan.weather, b.scan.weather) and np.array_equal(a.occupancy, b.occupancy)
    assert np.array_equal(short.radar_frame(1).scan.points, long.radar_frame(1).scan.points)
