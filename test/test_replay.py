"""``rolls replay``: offline through the shared pipeline into a new rosbag2, and equal to the
live node (in-process over DDS, and ``--live`` playback with recording) on the same bag."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from test_node_support import (NodeHarness, bag_messages, bag_raw, grid_array, random_checkpoint, real_predictor,
                               sim_bag)

from rolls_core.cli import main as rolls
from rolls_core.grid import GridSpec


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return random_checkpoint(tmp_path_factory.mktemp("ckpt") / "random.pt")


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    return sim_bag(tmp_path_factory.mktemp("sim"), frames=6, seed=3)


@pytest.fixture(scope="module")
def replayed(ckpt, bag, tmp_path_factory):
    out = tmp_path_factory.mktemp("replay") / "out"
    assert rolls(["replay", "--bag", str(bag), "--out", str(out), "--checkpoint", str(ckpt)]) == 0
    return out


def test_offline_replay_writes_the_node_topics_at_the_input_stamps(replayed, bag, capsys):
    from msg_adapters import image_to_numpy, occupancy_grid_to_numpy

    radar = bag_messages(bag, "/radar/points")
    assert len(radar) >= 6
    stamps = [s for s, _ in radar]
    grids = bag_messages(replayed, "/rolls/occupancy")
    assert [s for s, _ in grids] == stamps  # one grid per cloud, none dropped offline, in order
    assert [t for t, _ in bag_raw(replayed, "/rolls/occupancy")] == stamps  # bag time = input stamp
    for _, msg in grids:
        g = occupancy_grid_to_numpy(msg)
        assert g.grid.shape == (128, 128) and g.frame_id == "base_footprint"
        assert g.resolution == pytest.approx(0.4) and g.origin[:2] == pytest.approx((0.0, -25.6))
    heights = bag_messages(replayed, "/rolls/height")
    assert [s for s, _ in heights] == stamps
    assert image_to_numpy(heights[0][1]).shape == (128, 128)
    assert [s for s, _ in bag_messages(replayed, "/rolls/occupancy_3d")] == stamps
    diags = bag_messages(replayed, "/diagnostics")
    values = {kv.key: kv.value for kv in diags[-1][1].status[0].values}
    assert int(values["clouds_processed"]) == len(stamps) and values["model_id"] == "random-test"
    unknown = sum(int((occupancy_grid_to_numpy(m).grid == -1).sum()) for _, m in grids)  # outside the view too
    assert 0.0 <= float(values["shadow_share"]) < 1.0 and int(values["cells_in_shadow"]) <= unknown
    assert int(values["cells_visible"]) + unknown - int(values["cells_in_shadow"]) == 128 * 128 * len(stamps)
    assert not (replayed.parent / f".{replayed.name}.tmp-{os.getpid()}").exists()


def test_replay_refuses_bad_arguments_with_one_line(ckpt, bag, replayed, tmp_path, capsys):
    assert rolls(["replay", "--bag", str(bag), "--out", str(replayed), "--checkpoint", str(ckpt)]) == 1
    assert "exists already" in capsys.readouterr().err
    assert rolls(["replay", "--bag", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 1
    assert "no such bag" in capsys.readouterr().err
    assert rolls(["replay", "--bag", str(bag), "--out", str(tmp_path / "o"), "--checkpoint", str(ckpt),
                  "--topic", "/lidar/nope"]) == 1
    err = capsys.readouterr().err
    assert "no topic '/lidar/nope'" in err and err.count("\n") == 1
    assert rolls(["replay", "--bag", str(bag), "--out", str(tmp_path / "o"),
                  "--checkpoint", str(tmp_path / "missing.pt")]) == 1
    assert "missing.pt" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # nothing half-written


def test_extrinsic_from_bag_is_the_simulator_rig(bag):
    """/tf_static holds base_footprint->base_link (identity: the simulator's base_link is on the
    ground) and base_link->radar; the radar's pose in base_footprint is what
    params/occupancy_node.yaml ships for the simulator's rig (xyz 3.6 0.15 0.7, rpy -0.3 -1.5 0.8 deg)."""
    from rolls_ros.params import load_params_file
    from rolls_ros.replay import bag_extrinsic, base_frame

    assert base_frame(GridSpec()) == "base_footprint"
    assert base_frame(GridSpec(frame_id="lidar", ground_aligned=False)) == "base_footprint"
    xyz, rpy = bag_extrinsic(bag, "radar", "base_footprint")
    shipped_xyz, shipped_rpy = load_params_file(Path(__file__).parents[1] / "params" / "occupancy_node.yaml").extrinsic
    np.testing.assert_allclose(xyz, [3.6, 0.15, 0.7], atol=1e-9)
    np.testing.assert_allclose(xyz, shipped_xyz, atol=1e-9)
    np.testing.assert_allclose(rpy, shipped_rpy, atol=1e-9)


def test_offline_replay_and_live_node_give_identical_grids(ckpt, bag, replayed):
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2

    offline = {s: np.array(grid_array(m)) for s, m in bag_messages(replayed, "/rolls/occupancy")}
    h = NodeHarness(real_predictor(ckpt))
    try:
        for _, raw in bag_raw(bag, "/radar/points"):
            msg = h.send_and_wait(deserialize_message(raw, PointCloud2))
            key = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            np.testing.assert_array_equal(grid_array(msg), offline[key])
    finally:
        h.close()


def test_live_playback_records_what_offline_replay_writes(ckpt, bag, replayed, tmp_path):
    from rolls_ros.replay import play_live

    offline = {s: np.array(grid_array(m)) for s, m in bag_messages(replayed, "/rolls/occupancy")}
    h = NodeHarness(real_predictor(ckpt))
    try:
        out = tmp_path / "live"
        summary = play_live(bag, "/radar/points", rate=0.5, record_out=out, record_wait=2.0, domain_id=h.domain)
    finally:
        h.close()
    assert summary["published"] == len(offline)
    live = bag_messages(out, "/rolls/occupancy")
    assert len(live) >= len(offline) // 2  # best-effort input at half speed: most clouds make it
    for stamp, msg in live:
        np.testing.assert_array_equal(grid_array(msg), offline[stamp])
    assert [t for t, _ in bag_raw(out, "/rolls/occupancy")] == [s for s, _ in live]


def test_extrinsic_from_bag_replays_like_the_shipped_params(ckpt, bag, replayed, tmp_path, capsys):
    out = tmp_path / "from_tf"
    assert rolls(["replay", "--bag", str(bag), "--out", str(out), "--checkpoint", str(ckpt),
                  "--extrinsic-from-bag"]) == 0
    printed = capsys.readouterr().out
    assert "replayed" in printed and "of the visible cells published unknown behind obstacles" in printed
    a = [grid_array(m) for _, m in bag_messages(replayed, "/rolls/occupancy")]
    b = [grid_array(m) for _, m in bag_messages(out, "/rolls/occupancy")]
    # The shipped values are the bag's up to the float rounding of its quaternion (1e-9 m, rad): a
    # point within that of a voxel face may land in the neighbour, so nearly all cells must agree.
    assert len(a) == len(b) and np.mean([np.mean(x == y) for x, y in zip(a, b)]) >= 0.999


def test_clouds_at_the_radars_detection_limit_are_counted_and_named(bag, tmp_path, capsys):
    import yaml

    from test_node_support import require_default_model

    require_default_model()  # a model whose grid has free cells to cut

    shipped = Path(__file__).resolve().parents[1] / "params" / "occupancy_node.yaml"
    params = yaml.safe_load(shipped.read_text())
    params["occupancy_node"]["ros__parameters"]["detection_limit"] = 50  # every scan holds more
    params["occupancy_node"]["ros__parameters"]["obstacle"]["saturated_reach"] = True
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(params))
    out = tmp_path / "limited"
    sensor = tmp_path / "low_threshold.yaml"  # the simulator's fields, a threshold far below every return:
    sensor.write_text("detection_threshold: -40.0\n")  # a reach of a few metres, so the cut bites
    assert rolls(["replay", "--bag", str(bag), "--out", str(out), "--params", str(path), "--sensor", str(sensor)]) == 0
    n = len(bag_messages(bag, "/radar/points"))
    assert (f"saturated: {n} clouds held 50 points, the radar's detection limit: far, weak obstacles can be "
            "missing from them") in capsys.readouterr().out
    values = {kv.key: kv.value for kv in bag_messages(out, "/diagnostics")[-1][1].status[0].values}
    assert int(values["clouds_saturated"]) == n and int(values["detection_limit"]) == 50
    assert int(values["clouds_cut_at_reach"]) == n  # obstacle.saturated_reach: each grid cut at its reach
    # every -1 in view is the shadow's or the cut's, never both: the cells still add up
    from msg_adapters import occupancy_grid_to_numpy

    unknown = sum(int((occupancy_grid_to_numpy(m).grid == -1).sum()) for _, m in bag_messages(out, "/rolls/occupancy"))
    shadow, cut = int(values["cells_in_shadow"]), int(values["cells_cut_at_reach"])
    assert cut > 0 and int(values["cells_visible"]) + unknown - shadow - cut == 128 * 128 * n


def test_live_arguments_are_checked(bag, capsys):
    assert rolls(["replay", "--bag", str(bag), "--live", "--rate", "0"]) == 1
    assert "--rate must be a positive number" in capsys.readouterr().err
    assert rolls(["replay", "--bag", str(bag), "--live", "--extrinsic-from-bag"]) == 1
    assert "--extrinsic-from-bag is for offline replay" in capsys.readouterr().err
    assert rolls(["replay", "--bag", str(bag)]) == 1
    assert "--out is required" in capsys.readouterr().err
