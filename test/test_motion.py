"""Radar motion: Doppler ego-velocity, compensation, buffers, dynamic grid, TemporalInput."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from rolls_core.geometry import from_xyz_rpy, invert
from rolls_core.grid import GridSpec
from rolls_core.motion import (BEFORE_ODOM, DYN_MOVING, DYN_STATIC, DYN_UNKNOWN, NO_ODOM, ODOM_GAP, ODOM_STALE,
                               OdometryBuffer, ScanBuffer, ScanEntry, accumulate, compensate_doppler, directions,
                               doppler_ego_velocity, dynamic_grid, interpolate_pose, relative_transform,
                               static_residual)
from rolls_core.temporal import DYNAMIC_GRID_TOPIC, DYNAMIC_TOPIC, TemporalInput, odometry_to_pose

MOUNT = from_xyz_rpy([3.6, 0.15, 0.7, 0.0, np.radians(-1.5), np.radians(0.8)])  # base -> radar
MS = 1_000_000


def _fov_points(rng, n, r=(5.0, 40.0)):
    """``[n, 3]`` radar-frame points in a +-56 deg x +-12 deg field of view."""
    az, el = rng.uniform(-0.98, 0.98, n), rng.uniform(-0.2, 0.2, n)
    rr = rng.uniform(*r, n)
    return np.column_stack([rr * np.cos(el) * np.cos(az), rr * np.cos(el) * np.sin(az), rr * np.sin(el)])


def _wall():
    """A static wall 12 m ahead of the base: x = 12, y in [-4, 4], z in [0.2, 2] (base frame)."""
    y, z = np.meshgrid(np.linspace(-4, 4, 41), np.linspace(0.2, 2.0, 10))
    return np.column_stack([np.full(y.size, 12.0), y.ravel(), z.ravel()])


def _scan(world, pose, power=20.0, v_sensor=None):
    """World points seen from base pose ``pose`` -> ``[N, 5]`` float32 radar frame; Doppler of a
    static scene for the radar velocity ``v_sensor`` (radar frame), else 0."""
    p = (invert(pose @ MOUNT) @ np.column_stack([world, np.ones(len(world))]).T).T[:, :3]
    dop = np.zeros(len(p)) if v_sensor is None else -directions(p) @ v_sensor
    return np.column_stack([p, np.full(len(p), power), dop]).astype(np.float32)


def _pose(x, y, yaw_deg):
    return from_xyz_rpy([x, y, 0.0, 0.0, 0.0, np.radians(yaw_deg)])


# ---- compensation -------------------------------------------------------------------------------
def test_static_wall_from_two_poses_lands_on_itself():
    a, b = _pose(0.0, 0.0, 0.0), _pose(1.5, 0.3, 6.0)
    old, new = _scan(_wall(), a), _scan(_wall(), b)
    acc = accumulate([old, new], [relative_transform(a, b, MOUNT), np.eye(4)], [0.1, 0.0])
    assert acc.shape == (2 * len(new), 6)
    np.testing.assert_allclose(acc[: len(old), :3], new[:, :3], atol=1e-4)
    assert np.all(acc[: len(old), 5] == np.float32(0.1)) and np.all(acc[len(old):, 5] == 0)
    # without the compensation the wall would stand 1.5 m off: the check can fail
    assert np.abs(old[:, 0] - new[:, 0]).min() > 1.0


def test_temporal_input_accumulates_by_odometry():
    grid = GridSpec()
    a, b = _pose(0.0, 0.0, 0.0), _pose(1.0, 0.05, 2.0)
    ti = TemporalInput(grid, MOUNT, k=3)
    for t, pose in ((0, a), (100, b)):  # odometry at both scan stamps
        ti.odom.add(t * MS, pose)
    ti.process(_scan(_wall(), a), 0)
    out = ti.process(_scan(_wall(), b), 100 * MS)
    assert out.status["mode"] == "odom" and out.status["k"] == 2 and out.status["fallback"] == ""
    n = len(_wall())
    np.testing.assert_allclose(out.points[:n, :3], out.points[n:, :3], atol=1e-4)
    assert out.points.shape == (2 * n, 5)


def test_temporal_input_falls_back_to_doppler_motion():
    """No odometry: the Doppler fit of the current scan moves the older one (straight at 8 m/s)."""
    rng = np.random.default_rng(1)
    world = np.vstack([_wall(), np.column_stack([rng.uniform(15, 40, 300), rng.uniform(-20, 20, 300),
                                                 rng.uniform(0.2, 3, 300)])])
    v_base = np.array([8.0, 0.0, 0.0])
    v_s = MOUNT[:3, :3].T @ v_base
    a, b = _pose(0.0, 0.0, 0.0), _pose(0.8, 0.0, 0.0)  # 0.1 s apart
    ti = TemporalInput(GridSpec(), MOUNT, k=2, seed=3)
    ti.process(_scan(world, a, v_sensor=v_s), 0)
    out = ti.process(_scan(world, b, v_sensor=v_s), 100 * MS)
    assert out.status["mode"] == "doppler" and out.status["ego_source"] == "doppler"
    assert out.status["fallback"] == NO_ODOM
    np.testing.assert_allclose(out.status["ego_velocity"], v_s, atol=1e-3)
    n = len(world)
    np.testing.assert_allclose(out.points[:n, :3], out.points[n:, :3], atol=5e-3)


# ---- Doppler fit --------------------------------------------------------------------------------
@pytest.mark.parametrize("outliers", ["random", "one_vehicle"])
def test_doppler_fit_recovers_ego_velocity_with_moving_outliers(outliers):
    rng = np.random.default_rng(0)
    v = np.array([6.0, -0.4, 0.1])
    p = _fov_points(rng, 400)
    d = directions(p)
    dop = -d @ v + rng.normal(0, 0.05, len(p))
    k = int(0.3 * len(p))
    if outliers == "random":  # movers in every direction, 2 to 10 m/s
        vo = rng.normal(size=(k, 3)) * rng.uniform(2, 10, (k, 1))
    else:  # one close vehicle: its points share one velocity and fill a narrow sector
        p[:k] = _fov_points(rng, k, r=(4.0, 6.0)) * [1, 0.2, 1]
        d = directions(p)
        dop = -d @ v + rng.normal(0, 0.05, len(p))
        vo = np.tile([9.0, 0.0, 0.0], (k, 1))
    dop[:k] += np.einsum("ij,ij->i", d[:k], vo)
    fit = doppler_ego_velocity(p, dop, np.random.default_rng(5))
    assert fit.velocity is not None and fit.reason == ""
    assert np.linalg.norm(fit.velocity[:2] - v[:2]) < 0.05
    # z rests on the +-11 deg of elevation only: within 3 of its own sigma, itself small
    assert abs(fit.velocity[2] - v[2]) < 3 * fit.sigma[2] and fit.sigma[2] < 0.05
    assert fit.inliers[k:].mean() > 0.95 and fit.inliers[:k].mean() < 0.1
    comp = compensate_doppler(p, dop, fit.velocity)
    assert np.abs(comp[k:]).max() < 0.3  # static points: ~0 after compensation


def _lead_vehicle_scan(rng, v, n_static=12, n_vehicle=18, lead_speed=9.0):
    """A sparse TI-like scan: ``n_static`` static points spread over the field of view and
    ``n_vehicle`` on a 2 x 4 m vehicle 8 m ahead driving at ``lead_speed`` in x (radar frame)."""
    st = _fov_points(rng, n_static, r=(3.0, 25.0))
    car = np.column_stack([rng.uniform(8.0, 12.0, n_vehicle), rng.uniform(-1.0, 1.0, n_vehicle),
                           rng.uniform(-0.3, 0.8, n_vehicle)])
    p = np.vstack([st, car])
    d = directions(p)
    dop = -d @ v + rng.normal(0, 0.05, len(p))
    dop[n_static:] += d[n_static:] @ np.array([lead_speed, 0.0, 0.0])
    return p, dop


def test_doppler_fit_is_not_outvoted_by_a_vehicle_ahead_in_a_sparse_scan():
    """Most points of a 30-point scan lie on one vehicle ahead (2-3 cells of 2 m): the static
    scene (12 points in as many cells) still wins, in 20 scans of 20."""
    v = np.array([10.9, -0.1, 0.0])
    for seed in range(20):
        rng = np.random.default_rng(seed)
        p, dop = _lead_vehicle_scan(rng, v)
        fit = doppler_ego_velocity(p, dop, rng, planar=True)
        assert fit.velocity is not None and np.linalg.norm(fit.velocity[:2] - v[:2]) < 0.3, seed
        assert fit.inliers[:12].mean() > 0.8 and fit.inliers[12:].mean() < 0.2


def test_a_confirmed_motion_is_held_through_a_scan_without_static_consensus():
    from rolls_core.temporal import HELD

    v = np.array([10.0, 0.0, 0.0])
    ti = TemporalInput(GridSpec(), MOUNT, k=1, planar=True)
    rng = np.random.default_rng(3)
    for i in range(4):  # the static scene confirms the motion
        p = _fov_points(rng, 40, r=(3.0, 25.0))
        out = ti.process(np.column_stack([p, np.full(40, 20.0), -directions(p) @ v]).astype(np.float32), i * 77 * MS)
        assert out.status["ego_source"] == "doppler" and out.status["fallback"] == ""
    # a truck filling the view, 2 m/s slower than the radar: every point says 2 m/s
    truck = np.column_stack([rng.uniform(5.0, 7.0, 40), rng.uniform(-3.0, 3.0, 40), rng.uniform(-0.5, 1.5, 40)])
    dop = -directions(truck) @ np.array([2.0, 0.0, 0.0])
    out = ti.process(np.column_stack([truck, np.full(40, 20.0), dop]).astype(np.float32), 4 * 77 * MS)
    np.testing.assert_allclose(out.status["ego_velocity"][:2], v[:2], atol=0.3)
    assert HELD in out.status["fallback"]
    assert out.moving.mean() > 0.9  # the truck moves at 8 m/s


def test_the_doppler_filter_averages_sparse_noisy_fits_at_constant_velocity():
    """40 points a scan, Doppler noise 0.3 m/s, 13 Hz, the radar at 10 m/s: the filtered estimate
    (the status's ego_velocity) errs less than the scans' own fits (measured: median 0.14 against
    0.17 m/s; the filter lets the motion change by 2 m/s^2, so it cannot average much more)."""
    v = np.array([10.0, 0.0, 0.0])
    ti = TemporalInput(GridSpec(), MOUNT, k=1, planar=True)
    rng = np.random.default_rng(4)
    raw, filtered = [], []
    for i in range(30):
        p = _fov_points(rng, 40, r=(3.0, 25.0))
        dop = -directions(p) @ v + rng.normal(0, 0.3, 40)
        raw.append(np.linalg.norm(doppler_ego_velocity(p, dop, np.random.default_rng(i), planar=True).velocity[:2] - v[:2]))
        out = ti.process(np.column_stack([p, np.full(40, 20.0), dop]).astype(np.float32), i * 77 * MS)
        filtered.append(np.linalg.norm(np.asarray(out.status["ego_velocity"])[:2] - v[:2]))
    assert np.median(filtered[5:]) < 0.9 * np.median(raw[5:]), (np.median(filtered[5:]), np.median(raw[5:]))


def test_doppler_fit_planar_and_too_few_points():
    rng = np.random.default_rng(2)
    v = np.array([5.0, 0.3, 0.0])
    p = _fov_points(rng, 40)
    dop = -directions(p) @ v  # the directions keep their elevation; the velocity is planar
    fit = doppler_ego_velocity(p, dop, rng, planar=True)
    np.testing.assert_allclose(fit.velocity, v, atol=1e-6)
    # an azimuth-only model would read the +-11 deg of elevation as a slower radar (cos 11 deg = 0.98)
    flat = p.copy()
    flat[:, 2] = 0.0
    assert np.linalg.norm(-directions(flat) @ v - dop) > 0.01
    few = doppler_ego_velocity(p[:3], dop[:3], rng)
    assert few.velocity is None and few.reason.startswith("too few points (3")
    assert not few.inliers.any()


# ---- buffers ------------------------------------------------------------------------------------
def test_scan_buffer_late_and_out_of_order_scans():
    buf = ScanBuffer(k_max=3, max_age_s=0.5)
    pts = np.zeros((1, 5), np.float32)
    for t in (100, 300, 200):  # 200 arrives late
        assert buf.insert(ScanEntry(t * MS, pts))
    assert [e.stamp_ns // MS for e in buf.entries] == [100, 200, 300]
    assert buf.insert(ScanEntry(750 * MS, pts))  # 100 and 200 fall out of the 0.5 s window
    assert [e.stamp_ns // MS for e in buf.entries] == [300, 750]
    assert not buf.insert(ScanEntry(150 * MS, pts))  # older than newest - max_age: not kept
    for t in (800, 850, 900):
        buf.insert(ScanEntry(t * MS, pts))
    assert [e.stamp_ns // MS for e in buf.entries] == [800, 850, 900]  # k_max
    assert [e.stamp_ns // MS for e in buf.window(850 * MS, 2)] == [800, 850]


def test_odometry_buffer_missing_late_out_of_order_and_gaps():
    odom = OdometryBuffer(max_age_s=5.0, max_gap_s=0.1, max_extrapolation_s=0.03)
    assert odom.pose_at(0) == (None, NO_ODOM)
    for t in (0, 40, 20):  # out of order: 20 ms after 40 ms
        odom.add(t * MS, _pose(t / 10, 0, 0))
    assert odom.stamps == [0, 20 * MS, 40 * MS]
    pose, why = odom.pose_at(30 * MS)  # interpolated between 20 and 40 ms: x = 3
    assert why == "" and pose[0, 3] == pytest.approx(3.0)
    assert odom.pose_at(60 * MS)[0][0, 3] == pytest.approx(6.0)  # 20 ms past the newest: extrapolated
    assert odom.pose_at(100 * MS) == (None, ODOM_STALE)  # the odometry is late for this scan
    odom.add(300 * MS, _pose(30, 0, 0))
    assert odom.pose_at(100 * MS) == (None, ODOM_GAP)  # 40 -> 300 ms: too far apart
    assert odom.pose_at(-5 * MS) == (None, BEFORE_ODOM)
    half = interpolate_pose(_pose(0, 0, 0), _pose(2, 0, 90), 0.5)
    np.testing.assert_allclose(half, _pose(1, 0, 45), atol=1e-12)


def test_temporal_input_reports_fallbacks_and_takes_late_odometry():
    a, b = _pose(0.0, 0.0, 0.0), _pose(1.0, 0.0, 0.0)
    ti = TemporalInput(GridSpec(), MOUNT, k=2)
    few = _scan(_wall()[:3], a)  # 3 points: no Doppler fit, no odometry
    out = ti.process(few, 0)
    assert out.status["mode"] == "single" and out.status["ego_source"] == "none"
    assert out.status["fallback"] == f"{NO_ODOM}; doppler: too few points (3 < 6)"
    ti.odom.add(0, a)  # odometry for the first scan comes late, then for the second
    ti.odom.add(100 * MS, b)
    out = ti.process(_scan(_wall(), b), 100 * MS)
    assert out.status["mode"] == "odom" and out.status["k"] == 2
    np.testing.assert_allclose(out.points[:3, :3], _scan(_wall()[:3], b)[:, :3], atol=1e-4)
    out = ti.process(_scan(_wall(), b), 400 * MS)  # odometry stops: 300 ms stale
    assert out.status["fallback"].startswith(ODOM_STALE) and out.status["mode"] != "odom"


def test_odometry_message_adapter():
    q = np.sin(np.radians(15)), np.cos(np.radians(15))  # 30 deg yaw
    msg = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=3, nanosec=5)),
                          pose=SimpleNamespace(pose=SimpleNamespace(position=SimpleNamespace(x=1.0, y=2.0, z=0.0),
                                                                    orientation=SimpleNamespace(x=0.0, y=0.0, z=q[0],
                                                                                                w=q[1]))),
                          twist=SimpleNamespace(twist=SimpleNamespace(linear=SimpleNamespace(x=4.0, y=0.0, z=0.0),
                                                                      angular=SimpleNamespace(x=0.0, y=0.0, z=0.5))))
    stamp, pose, twist = odometry_to_pose(msg)
    assert stamp == 3_000_000_005
    np.testing.assert_allclose(pose, _pose(1.0, 2.0, 30.0), atol=1e-12)
    np.testing.assert_allclose(twist, [4, 0, 0, 0, 0, 0.5])


# ---- dynamic grid and messages ------------------------------------------------------------------
def test_dynamic_grid_hand_placed_moving_point():
    grid = GridSpec()
    pts = np.array([[10.1, 0.1, 0.5], [20.1, 4.1, 0.5], [60.0, 0.0, 0.5]])  # the last: outside the grid
    visible = np.zeros(grid.bev_shape, bool)
    visible[:, 60:70] = True
    g = dynamic_grid(pts, np.array([True, False, True]), grid, visible)
    assert g.dtype == np.int8 and g.shape == (128, 128)
    assert g[25, 64] == DYN_MOVING  # floor(10.1 / 0.4), floor((0.1 + 25.6) / 0.4)
    assert np.count_nonzero(g == DYN_MOVING) == 1
    assert g[0, 60] == DYN_STATIC and g[50, 74] == DYN_UNKNOWN and g[0, 0] == DYN_UNKNOWN
    g2 = dynamic_grid(pts, np.array([True, False, True]), grid)  # no field of view: static detections
    assert g2[50, 74] == DYN_STATIC and np.count_nonzero(g2 == DYN_STATIC) == 1


def test_temporal_input_dynamic_outputs_and_messages():
    from msg_adapters import occupancy_grid_to_numpy, read_points, rosbags_classes

    grid = GridSpec()
    ti = TemporalInput(grid, np.eye(4))  # radar at the base origin: grid frame = radar frame
    rng = np.random.default_rng(4)
    p = _fov_points(rng, 200)
    v_s = np.array([5.0, 0.0, 0.0])
    dop = -directions(p) @ v_s
    p[:2] = [[10.1, 0.1, 0.5], [10.3, 0.2, 0.5]]  # two detections of one object approaching at 3 m/s
    dop[:2] = -directions(p[:2]) @ v_s - 3.0
    pts = np.column_stack([p, np.full(len(p), 15.0), dop]).astype(np.float32)
    out = ti.process(pts, 0)
    assert out.moving[:2].all() and not out.moving[2:].any()
    np.testing.assert_allclose(out.dynamic["v_r_comp"], [-3.0, -3.0], atol=1e-3)
    assert out.grid[25, 64] == DYN_MOVING
    classes = rosbags_classes()
    msgs = ti.build_messages(out, classes.header(grid.frame_id, classes.time(7)), classes)
    cloud = read_points(msgs[DYNAMIC_TOPIC])
    assert cloud.dtype.names == ("x", "y", "z", "v_r_comp", "power") and len(cloud) == 2
    np.testing.assert_array_equal(occupancy_grid_to_numpy(msgs[DYNAMIC_GRID_TOPIC]).grid, out.grid)


def test_single_scan_input_is_bit_identical():
    rng = np.random.default_rng(6)
    pts = np.column_stack([_fov_points(rng, 50), rng.normal(20, 5, 50), rng.normal(-5, 1, 50)]).astype(np.float32)
    ref = pts.copy()
    for k in (1, 5):  # k = 5 on its first scan has nothing older
        out = TemporalInput(GridSpec(), MOUNT, k=k).process(pts, 123)
        assert out.points.dtype == np.float32 and out.points.tobytes() == ref.tobytes()
    assert TemporalInput(GridSpec(), MOUNT, k=1).process(pts, 0).points is pts
    assert np.array_equal(pts, ref)  # the input is not modified


def test_deferred_moving_points_give_the_same_outputs_and_next_input():
    """process(defer_moving=True) leaves the moving points for later (the node publishes the grid
    first); completed, or completed by the next scan, everything equals the eager path."""
    rng = np.random.default_rng(5)
    world = np.column_stack([rng.uniform(8, 40, 300), rng.uniform(-20, 20, 300), rng.uniform(0.2, 3, 300)])
    v_s = MOUNT[:3, :3].T @ np.array([6.0, 0.0, 0.0])

    def scans(i):
        pts = _scan(world, _pose(0.6 * i, 0.0, 0.0), v_sensor=v_s)
        pts[:6, 4] -= 4.0  # one object approaching at 4 m/s: moving in every scan
        pts[:6, :3] = pts[0, :3] + rng.normal(0, 0.2, (6, 3))
        return pts

    frames = [scans(i) for i in range(4)]
    eager, lazy = TemporalInput(GridSpec(), MOUNT, k=3, seed=1), TemporalInput(GridSpec(), MOUNT, k=3, seed=1)
    for i, pts in enumerate(frames):
        a = eager.process(pts, i * 100 * MS)
        b = lazy.process(pts, i * 100 * MS, defer_moving=True)
        np.testing.assert_array_equal(a.points, b.points)  # the model input does not wait for the moving points
        assert b.moving is None and b.status["moving_points"] is None
        if i % 2:  # odd scans: completed by the caller; even ones: by the next process()
            b.complete()
            np.testing.assert_array_equal(a.moving, b.moving)
            np.testing.assert_array_equal(a.grid, b.grid)
            assert a.dynamic.tobytes() == b.dynamic.tobytes() and b.status == a.status
        assert a.moving[:6].sum() >= 4 and a.moving[6:].sum() <= 3
    assert a.status["k"] == 3 and len(a.points) < 3 * len(frames[0]) - 6  # older scans' moving points left out


def test_a_static_return_off_in_elevation_is_static_within_its_sensors_elevation_noise():
    """Radar moving 10 m/s forward. A static return straight ahead (true elevation 0, radial speed
    -10 m/s) measured 20 deg up: compensated with the measured direction it reads 0.6 m/s
    (10 x (1 - cos 20 deg)), past the 0.5 m/s bar; with a 10 deg elevation noise (2 sigma: 0..40 deg)
    an elevation that makes it static exists. A car approaching at 3 m/s stays moving."""
    v = np.array([10.0, 0.0, 0.0])
    up = np.array([[np.cos(np.radians(20.0)) * 20.0, 0.0, np.sin(np.radians(20.0)) * 20.0]])
    for doppler, plain, coarse in ((-10.0, 10.0 * (1 - np.cos(np.radians(20.0))), 0.0), (-13.0, None, 3.0)):
        d = np.array([doppler])
        r0 = static_residual(up, d, v, planar=True)
        assert r0[0] == pytest.approx(abs(compensate_doppler(up, d, v, planar=True)[0]), abs=1e-6)
        if plain is not None:
            assert r0[0] == pytest.approx(plain, abs=1e-5)
        assert static_residual(up, d, v, planar=True, elevation_sigma_deg=10.0)[0] == pytest.approx(coarse, abs=1e-5)
    # 3D: the extremes of d(el) . v inside the interval count (v with a z part, a point at 5 deg)
    p = np.array([[10.0, 0.0, 10.0 * np.tan(np.radians(5.0))]])
    v3 = np.array([8.0, 0.0, 1.0])
    el = np.radians(np.linspace(5.0 - 6.0, 5.0 + 6.0, 2001))
    best = np.min(np.abs(-7.0 + np.cos(el) * 8.0 + np.sin(el) * 1.0))
    assert static_residual(p, np.array([-7.0]), v3, elevation_sigma_deg=3.0)[0] == pytest.approx(best, abs=1e-4)

