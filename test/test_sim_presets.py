"""Simulated radars after real sensors (``rolls simulate --radar``): density, field of view,
the bag's power field in the sensor's own unit, and the default radar left as it was."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rolls_core.errors import RollsError
from rolls_core.sensors import BUILTIN
from rolls_core.sim import LidarConfig, RadarConfig, SimConfig, Simulator, simulate_bag
from rolls_core.sensors import bag_sensor
from rolls_core.sim.cli import RADAR_PRESET_NAMES
from rolls_core.sim.presets import RADAR_PRESETS, preset_radar_config
from rolls_core.sim.radar import simulate_radar
from rolls_core.sim.simulate import _RADAR, _rng

SENSORS = [n for n in RADAR_PRESETS if n != "default"]
SMALL_LIDAR = LidarConfig(beams=16, azimuth_steps=128)


def radar_scans(preset: str, scenario: str = "urban", scans: int = 8, seed: int = 4):
    sim = Simulator(SimConfig(scenario=scenario, frames=10, seed=seed, radar_preset=preset))
    return sim, [sim.radar_frame(m).scan for m in range(scans)]


def read_radar_clouds(bag: Path):
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == "/radar/points"]
        return [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=conns)]


def test_cli_names_the_presets():
    assert tuple(RADAR_PRESETS) == RADAR_PRESET_NAMES
    assert all(RADAR_PRESETS[n].sensor in BUILTIN for n in RADAR_PRESETS)


@pytest.mark.parametrize("preset", SENSORS)
def test_points_per_scan_near_the_sensor_median_and_inside_its_field_of_view(preset):
    p = RADAR_PRESETS[preset]
    sim, scans = radar_scans(preset)
    median = np.median([len(s.points) for s in scans])
    target = p.points_p50()  # TI 41, ZF 300 (measured), ARS548 800, Oculii Eagle 4000
    assert 0.5 * target <= median <= 2.0 * target, (preset, median, target)
    if preset == "ti_iwr6843":
        assert 20 <= median <= 80
    assert max(len(s.points) for s in scans) <= sim.radar.max_points
    # azimuth half angle and elevation noise come from the input-side preset
    half = p.sensor_preset().azimuth_half_deg
    assert sim.radar.azimuth_fov_deg == half and sim.radar.elevation_noise_deg == p.sensor_preset().elevation_sigma_deg
    xyz = np.concatenate([np.column_stack([s.true_xyz[:, 0], s.true_xyz[:, 1]]) for s in scans])
    az = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    assert np.abs(az).max() <= half + 1e-6  # noise-free positions lie inside the field of view
    r = np.linalg.norm(np.concatenate([s.true_xyz for s in scans]), axis=1)
    assert r.max() <= sim.radar.max_range + 1e-6


def test_ti_elevation_spread_is_wider_than_the_default_radar():
    def spread(preset):
        _, scans = radar_scans(preset, scans=6)
        pts = np.concatenate([s.points for s in scans])
        xyz = np.column_stack([pts[c] for c in "xyz"]).astype(np.float64)
        el = np.degrees(np.arcsin(xyz[:, 2] / np.linalg.norm(xyz, axis=1)))
        return np.percentile(el, 95) - np.percentile(el, 5)

    assert spread("ti_iwr6843") > spread("default") + 15.0  # elevation sigma 10 deg against 1.5 deg


@pytest.mark.parametrize("preset", SENSORS)
def test_bag_power_in_the_sensor_unit_decodes_back_onto_the_model_scale(tmp_path, preset):
    cfg = SimConfig(frames=3, seed=4, lidar=SMALL_LIDAR, radar_preset=preset)
    simulate_bag(cfg, tmp_path / "bag", progress=False)
    sensor = RADAR_PRESETS[preset].sensor_preset()
    assert bag_sensor(tmp_path / "bag") == preset  # the bag names the data.sensor that decodes it
    clouds = read_radar_clouds(tmp_path / "bag")
    names = [f.name for f in clouds[0].fields]
    assert names == ["x", "y", "z", sensor.power_fields[0], sensor.doppler_fields[0]]
    sim = Simulator(cfg)
    truth = [sim.radar_frame(m).scan.points for m in range(len(clouds))]
    for cloud, pts in zip(clouds, truth):
        raw = np.frombuffer(bytes(cloud.data), np.float32).reshape(-1, 5)
        # e.g. RCS in dBsm = model dB - 28 for the ZF FRGen21 and the ARS548
        np.testing.assert_allclose(raw[:, 3], (pts["power"] - sensor.power_offset_db) / sensor.power_scale, atol=1e-4)
        decoded = sensor.decode(cloud).features
        np.testing.assert_allclose(decoded[:, 3], pts["power"], atol=1e-4)
        np.testing.assert_allclose(decoded[:, 4], pts["doppler"], atol=1e-5)


@pytest.mark.parametrize("preset", SENSORS)
def test_decoded_power_is_within_a_few_db_of_the_default_radar_on_the_same_world(preset):
    def median_power(name):
        _, scans = radar_scans(name, scans=6)
        return float(np.median(np.concatenate([s.points["power"] for s in scans])))

    assert abs(median_power(preset) - median_power("default")) <= 6.0


def test_default_preset_is_the_unchanged_radar(tmp_path):
    cfg = SimConfig(frames=3, seed=2, lidar=SMALL_LIDAR)
    assert cfg.radar_preset == "default" and preset_radar_config("default", cfg.radar) is cfg.radar
    simulate_bag(cfg, tmp_path / "bag", progress=False)
    assert bag_sensor(tmp_path / "bag") is None
    clouds = read_radar_clouds(tmp_path / "bag")
    assert [f.name for f in clouds[0].fields] == ["x", "y", "z", "power", "doppler"]
    # the radar model called directly, as before presets existed, gives the bag's bytes
    sim = Simulator(cfg)
    for m, cloud in enumerate(clouds):
        t = float(sim.radar_times()[m])
        state = sim.ego.state(t)
        pose = state.pose @ sim.base_radar
        scan = simulate_radar(sim.world.snapshot(t), pose.trans, pose.rot,
                              state.point_velocity(pose.trans - state.pose.trans), RadarConfig(), 0.0,
                              _rng(cfg.seed, _RADAR, m))
        assert bytes(cloud.data) == scan.points.tobytes()


def test_a_radar_value_you_set_wins_over_the_preset():
    r = preset_radar_config("zf_frgen21", RadarConfig(max_points=123))
    assert r.max_points == 123 and r.azimuth_fov_deg == BUILTIN["zf_frgen21"].azimuth_half_deg
    with pytest.raises(RollsError, match="radar_preset must be one of"):
        SimConfig(radar_preset="nope").validate()


def test_labels_decode_a_preset_bag_through_the_sensor_it_names(tmp_path):
    """`rolls labels` without data.sensor reads the bag's own preset (ZF RCS is 28 dB below the
    model's scale); a sensor the user names still wins."""
    from rolls_core.config import load_config
    from rolls_core.data import LabelsConfig
    from rolls_core.data.bags import iter_paired_scans

    cfg = SimConfig(frames=3, seed=4, lidar=SMALL_LIDAR, radar_preset="zf_frgen21")
    simulate_bag(cfg, tmp_path / "bag", progress=False)
    sim = Simulator(cfg)

    def first_power(overrides):
        report: dict = {}
        scan = next(iter_paired_scans(tmp_path / "bag", load_config(LabelsConfig, None, overrides), report))
        truth = sim.radar_frame(scan.index).scan.points["power"]
        return report["sensor"], np.sort(scan.radar[:, 3]), np.sort(truth)

    name, power, truth = first_power([])
    assert name == "zf_frgen21"
    np.testing.assert_allclose(power, truth, atol=1e-3)
    name, power, truth = first_power(["data.sensor=sim"])
    assert name == "sim"
    np.testing.assert_allclose(power, truth - 28.0, atol=1e-3)
