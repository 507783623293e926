"""The node's plain parts without ROS: parameter table, frames, pipeline stages."""
from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from rolls_core.errors import RollsError
from rolls_ros.params import PARAMS, NodeConfig, load_params_file
from rolls_core.geometry import matrix_to_rpy, quaternion_to_matrix, rpy_to_matrix
from msg_adapters import rosbags_diagnostic_classes
from rolls_ros.pipeline import InputRejected, OccupancyPipeline
from test_node_support import FakePredictor

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_params_file_equals_the_declared_defaults():
    assert load_params_file(ROOT / "params" / "occupancy_node.yaml").values == NodeConfig().values
    assert len({p.name for p in PARAMS}) == len(PARAMS)


def test_params_file_errors_name_file_and_key(tmp_path):
    bad = tmp_path / "p.yaml"
    bad.write_text("occupancy_node:\n  ros__parameters:\n    threads: 0\n")
    with pytest.raises(RollsError, match=r"p.yaml: parameter 'threads': 0 is outside 1 <= value <= 64"):
        load_params_file(bad)
    bad.write_text("occupancy_node:\n  ros__parameters:\n    thread: 2\n")
    with pytest.raises(RollsError, match=r"unknown parameter\(s\) \['thread'\]"):
        load_params_file(bad)
    bad.write_text("other_node:\n  ros__parameters: {}\n")
    with pytest.raises(RollsError, match="no 'occupancy_node: ros__parameters:' section"):
        load_params_file(bad)
    bad.write_text("/**:\n  ros__parameters:\n    device: auto\n    publish:\n      height: false\n")
    cfg = load_params_file(bad)
    assert cfg["device"] == "auto" and cfg["publish.height"] is False


def test_runtime_replace_refuses_read_only_and_checks_values():
    cfg = NodeConfig()
    with pytest.raises(RollsError, match="'checkpoint' cannot change while the node runs"):
        cfg.replace({"checkpoint": "x.pt"}, running=True)
    with pytest.raises(RollsError, match="expected true/false"):
        cfg.replace({"publish.height": 1}, running=True)
    assert cfg.replace({"fields.power": " rcs , snr "}).aliases == {"power": ("rcs", "snr")}
    assert cfg.aliases == {}


def test_rotations_by_hand():
    # yaw +90 deg turns x into y; pitch +90 deg turns x into -z; roll +90 deg turns y into z
    np.testing.assert_allclose(rpy_to_matrix([0, 0, math.pi / 2]) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(rpy_to_matrix([0, math.pi / 2, 0]) @ [1, 0, 0], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(rpy_to_matrix([math.pi / 2, 0, 0]) @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    rpy = [0.1, -0.2, 0.3]
    np.testing.assert_allclose(matrix_to_rpy(rpy_to_matrix(rpy)), rpy, atol=1e-12)
    # quaternion of yaw 90 deg: (0, 0, sin 45, cos 45)
    s = math.sqrt(0.5)
    np.testing.assert_allclose(quaternion_to_matrix([0, 0, s, s]), rpy_to_matrix([0, 0, math.pi / 2]), atol=1e-12)


def _fixed() -> FakePredictor:
    """Fixed outputs: these tests are about the pipeline's decode / transform / message layout,
    which must not depend on a model."""
    occ = np.zeros((4, 4, 2), np.float32)
    occ[3, 0, 1] = 0.9  # centre (3.5, -1.5, 1.5)
    occ[1, 2, 0] = 0.4  # below the 0.5 threshold
    obstacle = np.full((4, 4), -1, np.int8)
    obstacle[3, 0] = 90
    return FakePredictor(occ, obstacle)


def test_the_stand_in_has_the_whole_predictor_interface():
    from rolls_core.inference import Predictor

    public = {n for n in dir(Predictor) if not n.startswith("_")} - {"from_checkpoint"}
    assert public and public <= set(dir(FakePredictor)), public - set(dir(FakePredictor))


@pytest.fixture
def pipeline():
    from msg_adapters import rosbags_classes

    c = rosbags_classes()
    cfg = NodeConfig().replace({"radar_to_grid.xyz": [1.0, 0.0, 0.5], "radar_to_grid.rpy": [0.0, 0.0, math.pi],
                                "radar_frame": "radar"})
    return OccupancyPipeline(_fixed(), cfg, c, rosbags_diagnostic_classes(c.typestore)), c


def _cloud(c, pts, frame="radar"):
    from msg_adapters import numpy_to_pointcloud2

    return numpy_to_pointcloud2(pts, c.header(frame, (5, 6)), classes=c)


def test_pipeline_transforms_into_the_grid_and_builds_outputs(pipeline):
    p, c = pipeline
    pose = p.predictor.radar_pose
    assert pose.xyz.tolist() == [1.0, 0.0, 0.5] and pose.rpy.tolist() == [0.0, 0.0, math.pi]
    pts = np.zeros(2, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rcs", "<f4"), ("v_r", "<f4")])
    pts["x"], pts["y"], pts["z"], pts["rcs"], pts["v_r"] = [2, 0], [0, 1], [0, 0], [7, 8], [-1, 2]
    out = p.process(_cloud(c, pts))
    # yaw 180 deg then +(1, 0, 0.5): (2, 0, 0) -> (-1, 0, 0.5); (0, 1, 0) -> (1, -1, 0.5). rcs and v_r
    # are found by the default aliases and pass unchanged.
    np.testing.assert_allclose(p.predictor.seen, [[-1, 0, 0.5, 7, -1], [1, -1, 0.5, 8, 2]], atol=1e-6)
    assert out.stamp_ns == 5_000_000_006
    grid = out.messages["/rolls/occupancy"]
    assert (grid.info.width, grid.info.height, grid.info.resolution) == (4, 4, 1.0)
    assert grid.data[0 * 4 + 3] == 90 and (grid.data == -1).sum() == 15  # cell (3, 0): row j=0, column i=3
    occ3d = out.messages["/rolls/occupancy_3d"]
    assert occ3d.width == 1
    np.testing.assert_allclose(np.frombuffer(occ3d.data.tobytes(), np.float32), [3.5, -1.5, 1.5, 0.9], atol=1e-6)
    assert set(out.messages) == {"/rolls/occupancy", "/rolls/height", "/rolls/occupancy_3d",  # no BEV head
                                 "/rolls/dynamic", "/rolls/dynamic/grid"}


@pytest.mark.parametrize("mutate, kind", [
    (lambda m: setattr(m.header, "frame_id", "camera"), "wrong_frame"),
    (lambda m: setattr(m, "width", 2_000_000), "too_many_points"),
    (lambda m: setattr(m, "point_step", 4), "bad_cloud"),
])
def test_pipeline_rejects_bad_clouds_by_kind(pipeline, mutate, kind):
    p, c = pipeline
    pts = np.zeros(3, [("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    msg = _cloud(c, pts)
    mutate(msg)
    with pytest.raises(InputRejected) as info:
        p.process(msg)
    assert info.value.kind == kind
    assert p.stats.errors[kind] == 1 and p.predictor.seen is None


def test_clouds_that_fill_the_radars_detection_list_are_counted_and_cut_at_their_reach(pipeline):
    p, c = pipeline
    assert p.stats.detection_limit == 3000  # -1: the sensor preset's (sim: its radar's 3,000 strongest)
    p.apply_config(p.config.replace({"obstacle.saturated_reach": True}))  # off by default
    pts = np.zeros(3000, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("power", "<f4")])
    pts["x"], pts["power"] = -2.0, 40.0  # (3, 0, 0.5) in the grid
    pts["power"][7] = 32.0  # the weakest kept: 20 dB over the sim preset's detection threshold (12 dB)
    p.process(_cloud(c, pts))
    assert p.predictor.reach_m == pytest.approx(p.predictor.fov.max_range_m / 10)  # 10 ** (-20 / 20)
    p.process(_cloud(c, pts[:2999]))
    assert p.predictor.reach_m is None  # not full
    assert p.stats.counters["clouds_saturated"] == 1 and p.stats.counters["clouds_cut_at_reach"] == 1
    p.apply_config(p.config.replace({"detection_limit": 100}))
    assert p.stats.detection_limit == 100
    p.process(_cloud(c, pts[:100]))
    assert p.stats.counters["clouds_saturated"] == 2
    p.apply_config(p.config.replace({"detection_limit": 0}))
    p.process(_cloud(c, pts))
    assert p.stats.counters["clouds_saturated"] == 2 and p.stats.snapshot()["detection_limit"] == 0
    p.apply_config(p.config.replace({"detection_limit": -1, "sensor": "zf_frgen21"}))
    assert p.stats.detection_limit == 0  # a preset without a known limit: not checked


def test_the_reach_cut_is_off_by_default():
    from msg_adapters import rosbags_classes

    c = rosbags_classes()
    cfg = NodeConfig().replace({"radar_to_grid.xyz": [1.0, 0.0, 0.5], "radar_to_grid.rpy": [0.0, 0.0, math.pi],
                                "radar_frame": "radar", "detection_limit": 10})
    p = OccupancyPipeline(_fixed(), cfg, c, rosbags_diagnostic_classes(c.typestore))
    pts = np.zeros(10, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("power", "<f4")])
    pts["x"], pts["power"] = -2.0, 30.0
    p.process(_cloud(c, pts))
    assert p.predictor.reach_m is None and p.stats.counters["clouds_saturated"] == 1
    assert "clouds_cut_at_reach" not in p.stats.counters


def test_device_auto_falls_back_to_cpu_and_cuda_without_a_gpu_is_refused():
    from rolls_ros.predictor import resolve_device

    no_gpu = SimpleNamespace(cuda=SimpleNamespace(is_available=lambda: False), __version__="x")
    gpu = SimpleNamespace(cuda=SimpleNamespace(is_available=lambda: True), __version__="x")
    assert resolve_device("auto", no_gpu) == "cpu" and resolve_device("auto", gpu) == "cuda"
    assert resolve_device("cuda", gpu) == "cuda" and resolve_device("cpu", gpu) == "cpu"
    with pytest.raises(RollsError, match="cuda requested but torch sees no CUDA device"):
        resolve_device("cuda", no_gpu)


def test_occupancy_3d_keeps_the_most_probable_voxels_up_to_max_points(pipeline):
    p, _ = pipeline
    occ = np.zeros(p.grid.shape, np.float32)  # 4 x 4 x 2 voxels of 1 m, z in [0, 2)
    occ[0, 0, 0], occ[1, 0, 0], occ[2, 3, 1], occ[3, 3, 1], occ[0, 1, 1] = 0.7, 0.99, 0.8, 0.66, 0.64
    assert NodeConfig()["occupancy_3d.threshold"] == 0.65 and NodeConfig()["occupancy_3d.max_points"] == 20000
    all_ = p.occupied_voxels(occ, 0.65)
    assert all_["prob"].tolist() == pytest.approx([0.7, 0.99, 0.8, 0.66])  # 0.64 is below; grid order
    kept = p.occupied_voxels(occ, 0.65, max_points=2)
    # the two most probable, 0.99 at (1, 0, 0) and 0.8 at (2, 3, 1), in grid order
    assert kept["prob"].tolist() == pytest.approx([0.99, 0.8])
    np.testing.assert_allclose([kept["x"], kept["y"], kept["z"]], [[1.5, 2.5], [-1.5, 1.5], [0.5, 1.5]])
    assert p.stats.counters["occupancy_3d_voxels_cut"] == 2
    assert len(p.occupied_voxels(occ, 0.65, max_points=4)) == 4 and p.stats.counters["occupancy_3d_voxels_cut"] == 2
