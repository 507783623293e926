"""The live node over real DDS (in-process: client publisher -> OccupancyNode -> client
subscribers), with the real Predictor: output geometry and stamps, bad input, run-time
parameters, load."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from test_node_support import (NodeHarness, bag_messages, bag_raw, grid_array, gt_obstacle_cells, lidar_ground_cells,
                               publish_paced, radar_points, random_checkpoint, real_predictor, require_default_model,
                               rss_bytes, sim_bag)

pytest.importorskip("rclpy")


@pytest.fixture(scope="module")
def predictor(tmp_path_factory):
    return real_predictor(random_checkpoint(tmp_path_factory.mktemp("ckpt") / "random.pt"))


@pytest.fixture
def harness(predictor):
    h = NodeHarness(predictor)
    yield h
    h.close()


def test_grid_geometry_frame_and_stamp(harness, predictor):
    grid = predictor.grid
    X, Y, _ = grid.shape
    msg = harness.send_and_wait(harness.cloud(radar_points(800), stamp=(1234, 567_000_000)))
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1234, 567_000_000)
    assert msg.header.frame_id == grid.frame_id == "base_footprint"
    assert (msg.info.width, msg.info.height) == (X, Y) == (128, 128)
    assert msg.info.resolution == pytest.approx(0.4)
    # origin = corner of cell (0, 0): x_min, y_min of the default grid
    assert (msg.info.origin.position.x, msg.info.origin.position.y) == pytest.approx((0.0, -25.6))
    assert msg.info.origin.orientation.w == 1.0
    data = np.asarray(msg.data, dtype=np.int8)
    assert data.size == X * Y and data.min() >= -1 and data.max() <= 100
    # The other outputs of the same cloud carry the same stamp and cells.
    assert harness.wait(lambda: harness.heights and harness.clouds3d)
    height = harness.heights[-1]
    assert (height.header.stamp.sec, height.encoding, height.width, height.height) == (1234, "32FC1", X, Y)
    assert harness.clouds3d[-1].header.stamp.sec == 1234
    assert [f.name for f in harness.clouds3d[-1].fields] == ["x", "y", "z", "prob"]


def test_outputs_equal_the_pipeline_on_the_same_cloud(harness):
    """What arrives over DDS is exactly what the pipeline computes (the node adds nothing); the
    3D cloud holds the voxels at or above its threshold, at most ``occupancy_3d.max_points``."""
    from rclpy.parameter import Parameter

    # the random test model sits near p = 0.52 everywhere: at 0.5 every voxel qualifies, so the cap decides
    assert harness.node.set_parameters([Parameter("occupancy_3d.threshold", value=0.5)])[0].successful
    cloud = harness.cloud(radar_points(500, seed=3), stamp=(7, 0))
    live = grid_array(harness.send_and_wait(cloud))
    direct = harness.node.pipeline.predictor.predict(
        harness.node.pipeline.predictor.to_grid(harness.node.pipeline.decode(cloud)[0]))
    np.testing.assert_array_equal(live, direct.obstacle_grid)
    probs = direct.occupancy[direct.occupancy >= 0.5]
    cap = harness.node.pipeline.config["occupancy_3d.max_points"]
    assert harness.wait(lambda: any(c.header.stamp.sec == 7 for c in harness.clouds3d))
    cloud3d = next(c for c in harness.clouds3d if c.header.stamp.sec == 7)
    assert probs.size > cap == 20000
    assert cloud3d.width * cloud3d.height == cap
    kept = np.frombuffer(bytes(cloud3d.data), dtype=np.float32).reshape(-1, 4)[:, 3]
    assert kept.min() >= np.sort(probs)[-cap]  # the most probable voxels are the ones kept


def _through_node(harness, bag):
    """Every radar cloud of ``bag`` through the live node, one at a time; [(input msg, grid msg)]."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2

    out = []
    for _, raw in bag_raw(bag, "/radar/points"):
        cloud = deserialize_message(raw, PointCloud2)
        out.append((cloud, harness.send_and_wait(cloud)))
    return out


def test_simulated_bag_grids_have_the_grid_geometry_and_input_stamps(harness, predictor, tmp_path):
    pairs = _through_node(harness, sim_bag(tmp_path, frames=4, seed=5))
    assert len(pairs) >= 4
    for cloud, grid in pairs:
        assert grid.header.stamp == cloud.header.stamp and grid.header.frame_id == "base_footprint"
        assert (grid.info.width, grid.info.height, grid.info.resolution) == (128, 128, pytest.approx(0.4))
        assert (grid.info.origin.position.x, grid.info.origin.position.y) == pytest.approx((0.0, -25.6))
        g = grid_array(grid)
        assert (g == -1).any() and (g >= 0).any()  # cells outside the radar's field of view are unknown
        assert not (g[:, :][predictor.visible] == -1).any()  # ... and only those


OCCUPIED = 65  # Nav2 map_server's default occupied_thresh (0.65)


def test_occupied_cells_fall_on_the_simulators_obstacles(tmp_path):
    """Hit rate: of the cells the node marks occupied (>= 65, the occupied_thresh of Nav2's map
    server), the share within one cell of a ground-truth object column of the simulator
    (/eval/occupancy_gt, labels >= 2), against chance (the share of all visible cells near an
    object, about 0.35 in this scene); and free space: of the visible cells where the clean LiDAR
    scan hit the ground and no object is within two cells, the share the node leaves free.
    Measured on the same 10 frames (hit / chance / free): rasterised raw radar points
    0.89 / 0.35 / 0.93; the bundled model (ray supervision, five scans, uncalibrated, radar returns
    at obstacle height floored at 65) 0.73 / 0.35 / 0.98 (0.68 / 0.35 / 1.00 with the floor at 50); the same single-scan network with the fitted calibration, which marks fewer cells, 0.92 /
    0.35 / 1.00; the earlier model trained on the paper's supervision 0.55 / 0.35 / 0.985; a random
    model marks nothing (fails). The bars: 1.8x chance and 0.9 of the free space."""
    require_default_model()
    from scipy.ndimage import binary_dilation

    h = NodeHarness(real_predictor(None, threads=1))
    try:
        bag = sim_bag(tmp_path, frames=10, seed=1)
        pairs = _through_node(h, bag)
    finally:
        h.close()
    gts = bag_messages(bag, "/eval/occupancy_gt")
    lidar = dict(bag_messages(bag, "/lidar/points_clean"))  # same stamps as the ground truth
    gt_stamps = np.array([s for s, _ in gts])
    grid = h.node.pipeline.grid
    from rolls_core.data.bags import static_transforms

    t_grid_lidar = static_transforms(bag).lookup(grid.frame_id, "lidar")  # the clean scan is in the LiDAR frame
    ring = np.ones((3, 3), bool)
    hits = occupied = near_visible = visible = free_kept = free = 0
    for cloud, msg in pairs:
        stamp = cloud.header.stamp.sec * 1_000_000_000 + cloud.header.stamp.nanosec
        gt_stamp, gt = gts[int(np.argmin(np.abs(gt_stamps - stamp)))]  # the LiDAR scan nearest the radar's
        near = binary_dilation(gt_obstacle_cells(gt, grid), ring)
        far = ~binary_dilation(near, ring) & lidar_ground_cells(lidar[gt_stamp], grid, t_grid_lidar)
        g = grid_array(msg)
        occ, vis = g >= OCCUPIED, g >= 0
        hits += int((near & occ).sum())
        occupied += int(occ.sum())
        near_visible += int((near & vis).sum())
        visible += int(vis.sum())
        free_kept += int((far & vis & ~occ).sum())
        free += int((far & vis).sum())
    frames = len(pairs)
    hit_rate, chance, free_rate = hits / max(occupied, 1), near_visible / max(visible, 1), free_kept / max(free, 1)
    assert occupied >= 20 * frames, f"only {occupied} occupied cells in {frames} grids"
    figures = f"hit rate {hit_rate:.3f}, chance {chance:.3f}, free space kept {free_rate:.3f}"
    print(figures)
    assert hit_rate >= 1.8 * chance, figures
    assert free_rate >= 0.9, figures


def _bad_clouds(h: NodeHarness) -> dict:
    """One message per kind of bad input, as an rclpy PointCloud2."""
    from sensor_msgs.msg import PointCloud2, PointField

    good = radar_points(300, seed=1)
    empty = h.cloud(good[:0], stamp=(50, 0))
    no_z = h.cloud(good[["x", "y", "power"]], stamp=(51, 0))
    nan = good.copy()
    nan["x"] = np.nan
    all_nan = h.cloud(nan, stamp=(52, 0))
    huge = PointCloud2(header=h.classes.header("radar", (53, 0)), height=1, width=2_000_000,
                       fields=[PointField(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")],
                       is_bigendian=False, point_step=12, row_step=24_000_000, data=bytes(24_000_000), is_dense=True)
    short_step = h.cloud(good, stamp=(54, 0))
    short_step.point_step = 8  # fields x y z power doppler need 20 bytes
    wrong_frame = h.cloud(good, stamp=(55, 0), frame="camera")
    return {"empty": empty, "bad_cloud": [no_z, short_step], "empty_nan": all_nan, "too_many_points": huge,
            "wrong_frame": wrong_frame}


def test_bad_input_is_counted_and_the_node_keeps_serving(harness):
    h = harness
    h.send_and_wait(h.cloud(radar_points(300), stamp=(40, 0)))
    bad = _bad_clouds(h)
    sent = [bad["empty"], *bad["bad_cloud"], bad["empty_nan"], bad["too_many_points"], bad["wrong_frame"]]
    expected = {"errors.blind": 2, "errors.bad_cloud": 2, "errors.too_many_points": 1, "errors.wrong_frame": 1}
    stats = h.node.pipeline.stats
    for msg in sent:  # one at a time: a bad cloud replaced by the next one would not be counted
        before = sum(stats.errors.values())
        for _ in range(3):  # best effort QoS: resend until the node has seen it
            h.pub.publish(msg)
            deadline = time.monotonic() + 5
            while sum(stats.errors.values()) == before and time.monotonic() < deadline:
                time.sleep(0.02)
            if sum(stats.errors.values()) > before:
                break
    # A cloud with some NaN/Inf points is served, the bad points dropped and counted.
    partly = radar_points(300, seed=2)
    partly["z"][:10] = np.inf
    partly["power"][10:15] = np.nan
    grid = h.send_and_wait(h.cloud(partly, stamp=(60, 0)))
    assert grid.header.stamp.sec == 60
    # no grid for a cloud that cannot be decoded; an all-unknown one for the empty and the all-NaN cloud
    assert all(g.header.stamp.sec not in (51, 53, 54, 55) for g in h.grids)
    blind = [g for g in h.grids if g.header.stamp.sec in (50, 52)]
    assert {g.header.stamp.sec for g in blind} == {50, 52} and all((grid_array(g) == -1).all() for g in blind)
    diag = h.last_diagnostics(after=time.monotonic())
    for key, n in expected.items():
        assert int(diag[key]) >= n, (key, diag)
    assert int(diag["errors.blind"]) + int(diag["errors.bad_cloud"]) + int(diag["errors.too_many_points"]) \
        + int(diag["errors.wrong_frame"]) == int(diag["errors_total"])
    assert int(diag["nonfinite_points_dropped"]) == 300 + 15
    assert diag["level"] == b"\x01" and "bad input" in diag["message"]
    # ... and after the storm it still answers, with diagnostics back to OK.
    assert h.send_and_wait(h.cloud(radar_points(300, seed=4), stamp=(61, 0))).header.stamp.sec == 61
    assert h.last_diagnostics(after=time.monotonic())["level"] == b"\x00"


def test_runtime_parameters_take_effect_or_are_rejected_with_a_reason(harness):
    from rclpy.parameter import Parameter

    node, pipeline = harness.node, harness.node.pipeline
    p = np.array([[10.0, 0.0, 0.0, 1.0, 0.0]], np.float32)
    ahead = (100, 64)  # cell at x 40.2 m, y 0.2 m: straight ahead of the radar as shipped
    assert grid_array(harness.send_and_wait(harness.cloud(radar_points(200), stamp=(69, 0))))[ahead] >= 0
    res = node.set_parameters([Parameter("radar_to_grid.xyz", value=[1.0, 2.0, 0.5]),
                               Parameter("radar_to_grid.rpy", value=[0.0, 0.0, math.pi / 2])])
    assert all(r.successful for r in res), [r.reason for r in res]
    assert list(node.get_parameter("radar_to_grid.xyz").value) == [1.0, 2.0, 0.5]

    assert harness.wait(lambda: any(c.header.stamp.sec == 69 for c in harness.clouds3d), 5)  # on before
    node.set_parameters([Parameter("publish.occupancy_3d", value=False)])
    turned = grid_array(harness.send_and_wait(harness.cloud(radar_points(200), stamp=(70, 0))))
    # the predictor took the new pose with that cloud. yaw 90 deg: radar x (10 m ahead) is grid +y;
    # then the shift (1, 2, 0.5)
    np.testing.assert_allclose(pipeline.predictor.to_grid(p)[0, :3], [1.0, 12.0, 0.5], atol=1e-5)
    # The radar now looks along +y: 40 m ahead of the robot is 87 deg off its axis, unknown.
    assert turned[ahead] == -1 and turned[3, 120] >= 0  # (1.4, 22.2) m: 20 m along its new axis
    assert harness.wait(lambda: any(h.header.stamp.sec == 70 for h in harness.heights), 5)
    time.sleep(0.5)  # /rolls/occupancy_3d would follow the height image within milliseconds
    assert not any(c.header.stamp.sec == 70 for c in harness.clouds3d)  # toggled off

    rejected = {
        "occupancy_3d.threshold": (1.5, "1.5"),
        "radar_to_grid.rpy": ([0.0, 0.0, 4.0], "outside"),
        "radar_to_grid.xyz": ([1.0, 2.0], "3 numbers"),
        "threads": (4, "read-only"),
        "device": ("cuda", "read-only"),
        "max_points": (0, "0"),
    }
    for name, (value, why) in rejected.items():
        before = node.get_parameter(name).value
        (res,) = node.set_parameters([Parameter(name, value=value)])
        assert not res.successful, name
        assert why in res.reason, (name, res.reason)
        assert np.all(np.asarray(node.get_parameter(name).value) == np.asarray(before))
    assert pipeline.config.extrinsic == ([1.0, 2.0, 0.5], [0.0, 0.0, math.pi / 2])  # unchanged
    np.testing.assert_allclose(pipeline.predictor.to_grid(p)[0, :3], [1.0, 12.0, 0.5], atol=1e-5)


def _load_run(harness, seconds: float, rate_hz: float) -> dict:
    """Publish fresh clouds at ``rate_hz`` for ``seconds``; counters and latency of the period."""
    stats = harness.node.pipeline.stats
    stats.latency_ms.clear()
    before = stats.snapshot()
    i = publish_paced(harness, [harness.cloud(radar_points(1000, seed=s)) for s in range(8)], rate_hz, seconds, 1000)
    time.sleep(1.0)
    after = stats.snapshot()
    lat = np.asarray(stats.latency_ms)
    return {"sent": i, "received": after["clouds_received"] - before.get("clouds_received", 0),
            "processed": after["clouds_processed"] - before.get("clouds_processed", 0),
            "dropped": after.get("clouds_dropped", 0) - before.get("clouds_dropped", 0), "latency": lat}


def _run_load(harness, seconds: float):
    nominal = 13.0  # the simulator's radar rate (Hz)
    base = _load_run(harness, 3.0, nominal / 2)  # unloaded reference
    # Warm-up at the loaded rate: the heap (glibc arenas of the DDS, executor and worker threads)
    # grows to its working size in the first seconds (measured: flat from about 8 s on).
    _load_run(harness, 8.0, 5 * nominal)
    warm_rss = rss_bytes()
    loaded = _load_run(harness, seconds, 5 * nominal)
    end_rss = rss_bytes()
    return base, loaded, warm_rss, end_rss


def _check_load(base, loaded, warm_rss, end_rss):
    # Every received cloud was either processed or dropped (newest wins), never queued: the
    # backlog at the end is at most the one cloud in the slot and the one being processed.
    assert loaded["received"] - loaded["processed"] - loaded["dropped"] <= 2, loaded
    assert loaded["processed"] >= 10, loaded
    p99_base, p99_loaded = np.percentile(base["latency"], 99), np.percentile(loaded["latency"], 99)
    # Bounded latency: a queue would grow it with time; newest-wins keeps it near one
    # inference. 2x the unloaded p99 (the bound) plus 50 ms for a shared 2-core CI box.
    assert p99_loaded <= 2 * p99_base + 50.0, (p99_base, p99_loaded)
    assert end_rss <= 1.10 * warm_rss, (warm_rss, end_rss)


def test_load_5x_nominal_rate_keeps_up_by_dropping(harness):
    _check_load(*_run_load(harness, 10.0))


@pytest.mark.slow
def test_load_5x_nominal_rate_30s(harness):
    _check_load(*_run_load(harness, 30.0))


def test_bev_segmentation_is_published_only_by_a_model_with_that_head(tmp_path, predictor):
    from msg_adapters import image_to_numpy
    from sensor_msgs.msg import Image

    from rolls_ros.occupancy_node import OUTPUT_QOS
    from test_node_support import random_bev_seg_checkpoint

    assert predictor.has_bev_seg is False  # the plain model: the node advertises no BEV topic
    h = NodeHarness(predictor)
    try:
        assert h.node.count_publishers("/rolls/bev_segmentation") == 0
    finally:
        h.close()
    seg_predictor = real_predictor(random_bev_seg_checkpoint(tmp_path / "seg.pt"))
    assert seg_predictor.has_bev_seg
    h = NodeHarness(seg_predictor)
    try:
        seg, color = [], []
        h.client.create_subscription(Image, "/rolls/bev_segmentation", seg.append, OUTPUT_QOS)
        h.client.create_subscription(Image, "/rolls/bev_segmentation/color", color.append, OUTPUT_QOS)
        time.sleep(0.5)
        cloud = h.cloud(radar_points(400, seed=8), stamp=(90, 0))
        h.send_and_wait(cloud)
        deadline = time.monotonic() + 10
        while not (seg and color) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert seg and color
        pipeline = h.node.pipeline
        expected = seg_predictor.predict(seg_predictor.to_grid(pipeline.decode(cloud)[0])).bev_seg
        assert seg[-1].encoding == "mono8" and seg[-1].header.stamp.sec == 90
        np.testing.assert_array_equal(image_to_numpy(seg[-1]), expected)
        rgb = image_to_numpy(color[-1])
        assert color[-1].encoding == "rgb8" and rgb.shape == (128, 128, 3)
        from rolls_ros.pipeline import BEV_PALETTE

        np.testing.assert_array_equal(rgb, BEV_PALETTE[expected])
        # the grid goes out before the segmentation is computed (a deferred predict)
        order, seg_done = [], []
        finish = seg_predictor.finish_bev_seg

        def traced_finish():
            seg_done.append(len(order))
            return finish()

        seg_predictor.finish_bev_seg = traced_finish
        out = pipeline.process(cloud, lambda topic, msg: order.append(topic))
        assert order[0] == "/rolls/occupancy" and seg_done == [order.index("/rolls/bev_segmentation")]
        np.testing.assert_array_equal(out.result.bev_seg, expected)
        assert out.result.timings["bev_seg"] > 0
    finally:
        h.close()


def test_node_bev_seg_benchmark_suite_runs_and_reports_the_increment():
    """`rolls bench --suite node_bev_seg --quick`: the node with and without the default model's
    head, one run each; the figures are what the table says (no timing is asserted)."""
    require_default_model()
    from rolls_ros import bench_bev_seg

    res = bench_bev_seg.run(quick=True)
    rows = {r["model"]: r for r in res["table"]}
    assert set(rows) == {"with head", "without head"} and all(r["p50_ms"] > 0 for r in rows.values())
    assert res["delta_p50_ms"] == pytest.approx(rows["with head"]["p50_ms"] - rows["without head"]["p50_ms"])
    assert res["paired_delta_ms"] == [pytest.approx(res["delta_p50_ms"])]
    assert "bev_seg<=+10ms" in res["targets"] and "target <= +10 ms" in res["notes"][0]


def test_node_precision_benchmark_suite_runs_both_precisions():
    """`rolls bench --suite node_precision --quick`: the node with the fp32 and the bf16 backbone,
    one run each, and how many cells of the benchmark cloud's grid change Nav2 class (no timing
    is asserted)."""
    require_default_model()
    from rolls_ros import bench_precision

    res = bench_precision.run(quick=True)
    rows = {r["precision"]: r for r in res["table"]}
    assert set(rows) == {"fp32", "bf16"} and all(r["p50_ms"] > 0 for r in rows.values())
    assert res["speedup"] == pytest.approx(rows["fp32"]["p50_ms"] / rows["bf16"]["p50_ms"])
    assert 0.0 <= res["class_changed"] <= 0.05  # bfloat16 moves a few cells across a threshold, not many
    assert set(res["targets"]) == {"fp32<=25ms", "bf16<=25ms"} and "native bfloat16" in res["notes"][0]
    assert bench_precision.nav2_class(np.array([-1, 0, 24, 25, 64, 65, 100])).tolist() == [-1, 0, 0, 1, 1, 2, 2]
