"""The varied world scenarios: deterministic per seed, several object classes, and layouts
that differ in how much of the ground is open and how far the buildings stand from the road."""
from __future__ import annotations

import numpy as np
import pytest

from rolls_core.sim import LidarConfig, SimConfig, Simulator
from rolls_core.sim.cli import SCENARIOS as CLI_SCENARIOS
from rolls_core.sim.config import SCENARIOS
from rolls_core.sim.groundtruth import occupancy_labels
from rolls_core.sim.scenarios import BUILDERS, make_world
from rolls_core.sim.world import BUILDING, PEDESTRIAN, POLE, VEGETATION, VEHICLE

NEW = ("suburb", "parking", "industrial", "open", "mixed")


def layout_stats(scenario: str, seed: int = 0) -> dict:
    """Open share (BEV columns of the first frame's grid holding no object voxel), median lateral
    distance of the facade centres from the road within 250 m, objects per class in the world."""
    sim = Simulator(SimConfig(scenario=scenario, frames=20, seed=seed))
    state = sim.ego.state(0.0)
    occ = occupancy_labels(sim.world.snapshot(0.0), state.pose.trans, state.pose.rot, sim.grid)
    base = sim.world.base
    fac = np.flatnonzero(base.facade[: base.counts[0]])
    xy = base.box_center[fac, :2]
    # lateral distance to the road (these roads run along x: the centreline's y at the same x)
    road = sim.world.road.points
    near = np.abs(xy[:, 0]) < 250.0
    d = np.abs(xy[near, 1] - np.interp(xy[near, 0], road[:, 0], road[:, 1]))
    return {"open": 1.0 - float(((occ >= BUILDING) & (occ <= POLE)).any(axis=2).mean()),
            "facade_m": float(np.median(d)), "classes": np.bincount(base.label, minlength=7)}


def test_every_scenario_is_known_to_the_cli_and_config():
    assert tuple(BUILDERS) == SCENARIOS == CLI_SCENARIOS
    assert all(s in BUILDERS for s in NEW)


@pytest.mark.parametrize("scenario", NEW)
def test_same_seed_same_world_other_seed_other_world(scenario):
    a, b = make_world(scenario, 3, 200.0), make_world(scenario, 3, 200.0)
    np.testing.assert_array_equal(a.base.box_center, b.base.box_center)
    np.testing.assert_array_equal(a.base.cyl_xy, b.base.cyl_xy)
    np.testing.assert_array_equal(a.base.label, b.base.label)
    c = make_world(scenario, 4, 200.0)
    assert a.base.box_center.shape != c.base.box_center.shape or not np.array_equal(a.base.box_center,
                                                                                    c.base.box_center)
    # a longer run sees the same world near the start, plus more road
    longer = make_world(scenario, 3, 400.0)
    assert len(longer.base.label) > len(a.base.label)


@pytest.mark.parametrize("scenario", NEW)
def test_worlds_hold_several_classes_and_moving_objects(scenario):
    w = make_world(scenario, 0, 200.0)
    counts = np.bincount(w.base.label, minlength=7)
    assert np.count_nonzero(counts[[BUILDING, VEHICLE, PEDESTRIAN, VEGETATION, POLE]]) >= 4, counts
    assert counts[VEHICLE] > 0 and counts[PEDESTRIAN] > 0
    assert np.count_nonzero(w.motion) > 0  # traffic and walkers
    assert np.count_nonzero(make_world(scenario, 0, 200.0, moving_objects=False).lin_velocity) == 0


def test_layouts_differ_in_open_area_and_building_setback():
    stats = {s: layout_stats(s) for s in ("urban", "suburb", "parking", "industrial", "open")}
    # the open field/plaza leaves almost all the ground free; street canyons and car parks do not
    assert stats["open"]["open"] > 0.95
    assert stats["open"]["open"] > max(stats[s]["open"] for s in ("urban", "suburb", "parking")) + 0.1
    # sheds stand far back from the road (about 57 m), houses and urban facades about 21 m from it
    assert stats["industrial"]["facade_m"] > max(stats["suburb"]["facade_m"], stats["urban"]["facade_m"]) + 20.0
    # a car park holds far more cars than any street
    assert stats["parking"]["classes"][VEHICLE] > 3 * max(stats[s]["classes"][VEHICLE] for s in ("urban", "suburb"))


def test_mixed_draws_its_layouts_per_stretch():
    w = make_world("mixed", 0, 1200.0)  # several 200 m stretches
    x = w.base.box_center[:, 0]
    vehicles = [np.count_nonzero((w.base.label[: len(x)] == VEHICLE) & (x >= lo) & (x < lo + 200.0))
                for lo in np.arange(-100.0, 1100.0, 200.0)]
    assert max(vehicles) > 2 * min(vehicles) + 5  # stretches differ (car park or not)


@pytest.mark.parametrize("scenario", NEW)
def test_scans_see_the_world(scenario):
    sim = Simulator(SimConfig(scenario=scenario, frames=4, seed=0, lidar=LidarConfig(beams=32, azimuth_steps=256)))
    lidar = sim.lidar_frame(1, with_occupancy=False).scan.clean
    radar = sim.radar_frame(1).scan.points
    assert len(lidar) > 2000 and len(radar) > 50
