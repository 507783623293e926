"""Sensor presets: loading, YAML presets, power onto the model's scale, and the node pipeline's
handling of real sensors' input (any frame, zero stamps, range warnings); the recorded training
input range in ``rolls info``."""
from __future__ import annotations

import numpy as np
import pytest
import yaml

from rolls_core.config import to_dict
from rolls_core.errors import RollsError
from rolls_core.sensors import BUILTIN, POWER_TOLERANCE_DB, POWER_UNITS, SensorPreset, load_sensor
from rolls_ros.params import NodeConfig
from msg_adapters import rosbags_diagnostic_classes
from rolls_ros.pipeline import InputRejected, OccupancyPipeline
from test_node_support import FakePredictor


# ---- presets ----------------------------------------------------------------------------------
def test_every_builtin_preset_loads_and_maps_its_measured_median_near_the_simulators():
    assert set(BUILTIN) == {"sim", "ti_iwr6843", "conti_ars548", "oculii_eagle", "zf_frgen21"}
    sim_median = load_sensor("sim").typical_range()["power_db"][1]
    for name in BUILTIN:
        preset = load_sensor(name)
        preset.validate()
        assert preset.name == name and preset.power_unit in POWER_UNITS
        assert preset.power_fields and set(preset.aliases()) == {"power", "doppler"}
        typical = preset.typical_range()
        if typical is not None:  # the offsets bring a measured median within the node's tolerance
            assert abs(typical["power_db"][1] - sim_median) <= POWER_TOLERANCE_DB, name
    # RCS median -12.5 dBsm (View-of-Delft) + 28 dB; TI intensity 11 dB as it is
    assert load_sensor("zf_frgen21").typical_range()["power_db"][1] == 15.5
    assert load_sensor("ti_iwr6843").typical_range()["power_db"][1] == 11.0


def test_dbsm_and_linear_power_onto_the_model_scale_by_hand(tmp_path):
    zf = load_sensor("zf_frgen21")
    np.testing.assert_allclose(zf.to_model_power(np.array([-12.0, -40.0, 3.0])), [16.0, -12.0, 31.0])
    path = tmp_path / "amp.yaml"
    path.write_text("power_unit: linear\npower_scale: 0.5\npower_offset_db: -5\npower_range: [1.0e-3, 1.0e9]\n")
    amp = load_sensor(str(path))
    # 1000 -> 30 dB -> 0.5 * 30 - 5 = 10; 10 -> 10 dB -> 0
    np.testing.assert_allclose(amp.to_model_power(np.array([1000.0, 10.0])), [10.0, 0.0], atol=1e-5)
    assert amp.name == "amp"


def test_a_yaml_preset_round_trips(tmp_path):
    preset = SensorPreset(name="my_radar", power_fields=("snr",), doppler_fields=("vel", "v"), power_unit="dbsm",
                          power_offset_db=25.0, power_scale=1.5, doppler_scale=-1.0, power_range=(-60.0, 40.0),
                          elevation_sigma_deg=4.0, azimuth_half_deg=70.0, typical_power=(-30.0, -10.0, 5.0),
                          typical_points=(100.0, 200.0, 300.0), max_detections=512, detection_threshold=-20.0,
                          description="a radar of my own")
    path = tmp_path / "my_radar.yaml"
    path.write_text(yaml.safe_dump(to_dict(preset)))
    assert load_sensor(str(path)) == preset


@pytest.mark.parametrize("text, message", [
    ("power_unit: dBm\n", r"radar\.yaml: power_unit must be one of db_snr, dbsm, linear, got 'dBm'"),
    ("powr_unit: dbsm\n", r"radar\.yaml: unknown key\(s\) \['powr_unit'\]"),
    ("power_range: [10, 1]\n", r"radar\.yaml: power_range must be \[min, max\] with min < max"),
    ("power_unit: linear\npower_range: [0, 10]\n", r"radar\.yaml: power_range: a linear power needs min > 0"),
    ("power_offset_db: loud\n", r"radar\.yaml\.power_offset_db: expected a number, got 'loud'"),
    ("power_fields: [rcs\n", r"radar\.yaml: not valid YAML at line 2"),
    ("max_range_m: -3\n", r"radar\.yaml: max_range_m must be a positive number \(m\) or null, got -3"),
    ("doppler_planar: maybe\n", r"radar\.yaml\.doppler_planar: expected true/false, got 'maybe'"),
    ("max_detections: 0\n", r"radar\.yaml: max_detections must be a positive whole number or null, got 0"),
    ("max_detections: 2.5\n", r"radar\.yaml\.max_detections: expected"),
    ("detection_threshold: .nan\n", r"radar\.yaml: detection_threshold must be a finite number or null"),
])
def test_a_bad_yaml_preset_gives_one_error_naming_file_and_key(tmp_path, text, message):
    path = tmp_path / "radar.yaml"
    path.write_text(text)
    with pytest.raises(RollsError, match=message) as info:
        load_sensor(str(path))
    assert "\n" not in str(info.value)


def test_the_field_of_view_is_the_sensors_azimuth_and_reach():
    from rolls_core.inference import FovConfig
    from rolls_core.sensors import sensor_fov

    model = FovConfig(azimuth_half_deg=56.0, max_range_m=80.0, min_range_m=0.5)
    assert sensor_fov(model, load_sensor("sim")) == model  # the simulator's radar: the model's own
    assert sensor_fov(model, load_sensor("ti_iwr6843")) == FovConfig(60.0, 25.0, 0.5)
    assert sensor_fov(model, SensorPreset(max_range_m=300.0)).max_range_m == 80.0  # never past the model's
    with pytest.raises(RollsError, match="max_range_m must be a positive number"):
        SensorPreset(max_range_m=-5.0).validate()
    with pytest.raises(RollsError, match=r"need 0 <= min_range_m < max_range_m"):
        sensor_fov(model, SensorPreset(max_range_m=0.2))  # a reach inside the minimum range


def test_a_coarse_elevation_preset_fits_the_doppler_in_the_plane():
    assert load_sensor("ti_iwr6843").doppler_planar and not load_sensor("sim").doppler_planar
    for sensor, param, planar in (("sim", False, False), ("ti_iwr6843", False, True), ("sim", True, True)):
        p, _, _ = _pipeline(sensor=sensor, **{"temporal.planar": param})
        assert p.temporal.planar is planar, (sensor, param)


def test_the_simulated_ti_radar_reaches_as_far_as_its_sensor_preset_says():
    from rolls_core.sim.presets import RADAR_PRESETS

    ti = RADAR_PRESETS["ti_iwr6843"]
    assert ti.radar["max_range"] == load_sensor(ti.sensor).max_range_m


def test_an_unknown_sensor_names_the_builtins():
    with pytest.raises(RollsError, match=r"sensor 'vod': neither a built-in preset \(sim, ti_iwr6843, conti_ars548, "
                                         r"oculii_eagle, zf_frgen21\) nor a YAML file"):
        load_sensor("vod")


def test_data_config_takes_the_sensor_from_the_dataset_preset_and_checks_it():
    from rolls_core.config import from_dict
    from rolls_core.data import LabelsConfig

    assert from_dict(LabelsConfig, {}).data.radar_sensor().name == "sim"
    assert from_dict(LabelsConfig, {"data": {"preset": "ntu4dradlm"}}).data.sensor == "oculii_eagle"
    assert from_dict(LabelsConfig, {"data": {"sensor": "zf_frgen21"}}).data.radar_sensor().power_offset_db == 28.0
    with pytest.raises(RollsError, match=r"labels\.yaml\.data: sensor 'vod': neither a built-in preset"):
        from_dict(LabelsConfig, {"data": {"sensor": "vod"}}, "labels.yaml")



def test_paired_scans_decode_the_radar_through_data_sensor(tmp_path):
    """``rolls labels`` and ``rolls eval`` read radar scans through ``iter_paired_scans``."""
    from simdata import make_sim_bag

    from rolls_core.config import from_dict
    from rolls_core.data import LabelsConfig
    from rolls_core.data.bags import iter_paired_scans

    bag = make_sim_bag(tmp_path, frames=2)
    preset = tmp_path / "shifted.yaml"
    preset.write_text("power_fields: [power]\npower_unit: dbsm\npower_offset_db: 28\n")
    plain = list(iter_paired_scans(bag, from_dict(LabelsConfig, {})))
    shifted = list(iter_paired_scans(bag, from_dict(LabelsConfig, {"data": {"sensor": str(preset)}})))
    assert len(plain) == len(shifted) == 2
    for a, b in zip(plain, shifted):
        np.testing.assert_allclose(b.radar[:, 3], a.radar[:, 3] + 28.0, atol=1e-4)
        np.testing.assert_array_equal(b.radar[:, [0, 1, 2, 4]], a.radar[:, [0, 1, 2, 4]])

# ---- the node pipeline ------------------------------------------------------------------------
def _pipeline(input_range=None, **params):
    from msg_adapters import rosbags_classes

    c = rosbags_classes()
    # the radar half a metre above the ground: a mount on (or below) the ground is refused
    cfg = NodeConfig().replace({"radar_to_grid.xyz": [0.0, 0.0, 0.5], "radar_to_grid.rpy": [0.0, 0.0, 0.0],
                                **params})
    logs: list[tuple[str, str]] = []
    p = OccupancyPipeline(FakePredictor(input_range=input_range), cfg, c, rosbags_diagnostic_classes(c.typestore),
                          log=lambda level, message: logs.append((level, message)))
    return p, c, logs


def _cloud(c, power_field: str, power, frame: str = "radar", stamp=(5, 6)):
    """Points at x 1, 2, 3 ... (inside the stand-in's grid) with one power field and v_r."""
    from msg_adapters import numpy_to_pointcloud2

    n = len(power)
    pts = np.zeros(n, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), (power_field, "<f4"), ("v_r", "<f4")])
    pts["x"], pts["z"], pts[power_field], pts["v_r"] = 1 + np.arange(n) % 3, 0.5, power, 0.5
    return numpy_to_pointcloud2(pts, c.header(frame, stamp), classes=c)


def test_an_rcs_cloud_with_the_zf_preset_arrives_shifted_by_its_offset():
    p, c, logs = _pipeline(sensor="zf_frgen21")
    p.process(_cloud(c, "rcs", [-12.0, 3.0, 150.0]))  # 150 dBsm lies outside the preset's power range
    np.testing.assert_allclose(p.predictor.seen[:, 3], [16.0, 31.0])
    np.testing.assert_allclose(p.predictor.seen[:, 4], [0.5, 0.5])
    assert p.stats.counters["out_of_range_points_dropped"] == 1
    # fields.power still overrides the preset's fields
    p, c, _ = _pipeline(sensor="zf_frgen21", **{"fields.power": "snr"})
    p.process(_cloud(c, "snr", [-2.0]))
    assert p.predictor.seen[0, 3] == pytest.approx(26.0)


def test_a_cloud_far_off_the_reference_range_is_warned_once_naming_the_sensor_parameter():
    p, c, logs = _pipeline()  # sensor sim: the rcs field is read as it is
    for _ in range(2):
        p.process(_cloud(c, "rcs", [-15.0, -12.0, -10.0]))
    np.testing.assert_allclose(p.predictor.seen[:, 3], [-15.0, -12.0, -10.0])
    warnings = [m for level, m in logs if level == "warn"]
    power = [m for m in warnings if m.startswith("radar power median -12.0 dB")]
    assert len(power) == 1 and "-36.0 dB off the 24.0 dB of the simulator's typical range" in power[0]
    assert "set the sensor parameter" in power[0] and "zf_frgen21" in power[0]
    density = [m for m in warnings if "radar cloud has 3 points" in m]
    assert len(density) == 1 and "of the 2286 per scan" in density[0]  # p50 2286 / 5 = 457 > 3


def test_a_recorded_training_range_is_the_reference():
    recorded = {"power_db": [-20.0, -12.0, 0.0], "points_per_scan": [2.0, 10.0, 20.0], "scans": 5}
    p, c, logs = _pipeline(input_range=recorded, sensor="ti_iwr6843")  # TI intensity: dB as it is
    p.process(_cloud(c, "intensity", [10.0, 11.0, 12.0]))
    assert p.predictor.seen[:, 3].tolist() == [10.0, 11.0, 12.0]
    warnings = [m for level, m in logs if level == "warn"]
    assert warnings == [m for m in warnings if "the model's training data" in m]
    assert len(warnings) == 1 and "+23.0 dB off the -12.0 dB" in warnings[0]  # 3 points >= 10 / 5: no density


def test_radar_frame_empty_accepts_any_frame_and_logs_the_first_once():
    p, c, logs = _pipeline()
    assert p.config["radar_frame"] == ""
    for frame in ("", "ti_mmwave"):
        p.process(_cloud(c, "power", [20.0] * 3, frame=frame))
        assert p.predictor.seen.shape == (3, 5)
    frames = [m for level, m in logs if level == "info" and "first radar cloud" in m]
    assert len(frames) == 1 and "frame ''" in frames[0]
    p, c, _ = _pipeline(radar_frame="radar")  # a set frame still rejects the others
    with pytest.raises(InputRejected) as info:
        p.process(_cloud(c, "power", [20.0], frame="ti_mmwave"))
    assert info.value.kind == "wrong_frame"


def test_a_zero_stamp_is_kept_on_every_output_and_warned_once():
    p, c, logs = _pipeline()
    for _ in range(2):
        out = p.process(_cloud(c, "power", [20.0] * 3, stamp=(0, 0)))
        assert out.stamp_ns == 0 and set(out.messages) >= {"/rolls/occupancy", "/rolls/height"}
        for msg in out.messages.values():
            assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (0, 0)
    assert sum("zero header stamp" in m for level, m in logs if level == "warn") == 1


def test_a_bad_sensor_parameter_stops_the_pipeline_with_its_reason(tmp_path):
    with pytest.raises(RollsError, match="sensor 'sim2': neither a built-in preset"):
        _pipeline(sensor="sim2")



def test_the_node_serves_a_cloud_of_any_frame_with_a_zero_stamp_and_logs_once(tmp_path):
    pytest.importorskip("rclpy")
    from test_node_support import NodeHarness, radar_points, random_checkpoint, real_predictor

    h = NodeHarness(real_predictor(random_checkpoint(tmp_path / "random.pt")), {"radar_frame": ""})
    try:
        grid = h.send_and_wait(h.cloud(radar_points(40), stamp=(0, 0), frame="ti_mmwave"))
        assert (grid.header.stamp.sec, grid.header.stamp.nanosec) == (0, 0)
        assert h.send_and_wait(h.cloud(radar_points(40, seed=1), stamp=(3, 0), frame="")).header.stamp.sec == 3
        assert {"frame", "zero_stamp", "density"} <= h.node.pipeline._noticed
        assert h.node.pipeline.stats.errors["internal"] == 0  # the node's logger took every notice
    finally:
        h.close()

def test_a_short_range_sensor_publishes_unknown_past_its_reach(tmp_path):
    from msg_adapters import numpy_to_pointcloud2, rosbags_classes

    from test_node_support import radar_points, random_checkpoint, real_predictor

    c = rosbags_classes()
    pred = real_predictor(random_checkpoint(tmp_path / "random.pt"))
    grids = {}
    for sensor in ("sim", "ti_iwr6843", "sim"):  # a new pipeline on the same predictor: the model's own again
        cfg = NodeConfig().replace({"radar_to_grid.xyz": [0.0, 0.0, 0.5], "radar_to_grid.rpy": [0.0, 0.0, 0.0],
                                    "sensor": sensor})
        p = OccupancyPipeline(pred, cfg, c, rosbags_diagnostic_classes(c.typestore), log=lambda *a: None)
        pts = radar_points(40)
        pts = np.array(pts.tolist(), [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                                      ("velocity", "<f4")])
        msg = p.process(numpy_to_pointcloud2(pts, c.header("radar", (1, 0)), classes=c)).messages["/rolls/occupancy"]
        grids[sensor] = np.asarray(msg.data, np.int8).reshape(msg.info.height, msg.info.width).T  # [X, Y]
        if sensor == "ti_iwr6843":
            assert pred.fov.max_range_m == 25.0 and pred.fov.azimuth_half_deg == 60.0
    g = pred.grid
    cx, cy = np.meshgrid(g.axis_centers(0), g.axis_centers(1), indexing="ij")
    rng, az = np.hypot(cx, cy), np.degrees(np.abs(np.arctan2(cy, cx)))
    ti = grids["ti_iwr6843"]
    assert (ti[rng > 25.0] == -1).all() and (ti[(rng < 24.0) & (az < 59.0)] >= 0).all()
    assert (grids["sim"][(rng > 26.0) & (rng < 50.0) & (az < 55.0)] >= 0).all()  # the model's 80 m
    assert pred.model_fov.max_range_m == 80.0 and pred.fov == pred.model_fov
    # the node's parameters over the preset's: a TI configured for 40 m, a 45 deg half angle
    cfg = NodeConfig().replace({"radar_to_grid.xyz": [0.0, 0.0, 0.5], "radar_to_grid.rpy": [0.0, 0.0, 0.0],
                                "sensor": "ti_iwr6843", "fov.max_range": 40.0, "fov.azimuth_half": 45.0})
    logs = []
    OccupancyPipeline(pred, cfg, c, rosbags_diagnostic_classes(c.typestore), log=lambda *a: logs.append(a))
    assert [m for _, m in logs if m.startswith("field of view")] == [
        "field of view +-45 deg, 0 to 40 m (sensor 'ti_iwr6843', fov.* parameters): /rolls/occupancy is -1 outside it"]
    assert (pred.fov.max_range_m, pred.fov.azimuth_half_deg) == (40.0, 45.0)
    assert not pred.visible[(rng < 39.0) & (az > 46.0)].any() and pred.visible[(rng < 39.0) & (az < 44.0)].all()


# ---- the recorded training range in `rolls info` ------------------------------------------------
def test_rolls_info_shows_the_training_input_range_or_not_recorded(tmp_path, capsys):
    from test_train import config, make_cache

    from rolls_core import checkpoint
    from rolls_core.cli import main as rolls_main
    from rolls_core.data import RollsDataset
    from rolls_core.train import train

    cache = make_cache(tmp_path, {"seq.mcap": 10})  # 3 shards of 4, 4 and 2 frames; 24 radar points each
    train(config(cache, "data.val_fraction=0.2", "epochs=1", "max_steps=1"), tmp_path / "run")
    power = np.concatenate([RollsDataset(cache).frame(i)["radar"][:, 3] for i in range(8)])  # frames 8, 9: val
    assert rolls_main(["info", str(tmp_path / "run" / "last.pt")]) == 0
    out = capsys.readouterr().out
    p5, p50, p95 = (f"{round(float(v), 2):.4g}" for v in np.percentile(power, [5, 50, 95]))
    assert f"- power on the model's scale (dB): p5 {p5}, p50 {p50}, p95 {p95}\n" in out
    assert "- points per scan inside the grid: p5 24, p50 24, p95 24 (over 8 scans)\n" in out
    assert "input_range" not in out  # shown once, in its own section

    from test_node_support import random_checkpoint

    assert rolls_main(["info", str(random_checkpoint(tmp_path / "bare.pt"))]) == 0
    out = capsys.readouterr().out
    assert "## Radar input range (training data)\n\n(not recorded;" in out
    assert checkpoint.load(tmp_path / "bare.pt").input_range is None


def test_a_full_detection_lists_reach_by_hand():
    from rolls_core.sensors import saturated_reach

    power = np.array([30.0, 28.8, 40.0])
    assert saturated_reach(power, 3, 3, 8.8, 80.0) == pytest.approx(8.0)  # weakest 20 dB over the floor: a tenth
    assert saturated_reach(power, 5, 3, 8.8, 80.0) == pytest.approx(8.0)  # more than the limit: full too
    assert saturated_reach(power, 2, 3, 8.8, 80.0) is None  # not full
    assert saturated_reach(power, 3, 0, 8.8, 80.0) is None  # no limit known
    assert saturated_reach(power, 3, 3, None, 80.0) is None  # no floor known
    assert saturated_reach(np.array([5.0, 30.0]), 2, 2, 8.8, 80.0) == 80.0  # a kept return below the floor
    assert BUILTIN["sim"].max_detections == 3000 and BUILTIN["conti_ars548"].max_detections == 800
    assert BUILTIN["zf_frgen21"].max_detections is None
    # the floor: the radar's detection threshold on the model's scale (the simulator's radar.detection_threshold_db)
    assert BUILTIN["sim"].detection_floor_db() == 12.0 and BUILTIN["conti_ars548"].detection_floor_db() is None
    dbsm = SensorPreset(power_unit="dbsm", power_offset_db=28.0, detection_threshold=-16.0)
    assert dbsm.detection_floor_db() == pytest.approx(12.0)
