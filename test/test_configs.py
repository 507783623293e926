"""The ready-made configs (params/rolls.rviz, params/nav2_costmap_rolls.yaml) name only what the
node really publishes: each topic is in the node's topic table (rolls_ros/topics.py) or is its
input, with the QoS the node's publishers (rolls_ros/occupancy_node.py) use; frames, cell size
and obstacle heights are the grid's and the obstacle band's."""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml

pytest.importorskip("rclpy")
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy  # noqa: E402

from rolls_core.grid import GridSpec  # noqa: E402
from rolls_core.inference import ObstacleConfig  # noqa: E402
from rolls_ros.occupancy_node import INPUT_QOS, PUBLISHED_QOS  # noqa: E402
from rolls_ros.params import SPECS  # noqa: E402
from rolls_ros.topics import (DYNAMIC_GRID_TOPIC, DYNAMIC_TOPIC, OCCUPANCY_3D_TOPIC, OCCUPANCY_TOPIC,  # noqa: E402
                              OUTPUT_TYPES)

ROOT = Path(__file__).resolve().parents[1]
RVIZ_RELIABILITY = {"Reliable": ReliabilityPolicy.RELIABLE, "Best Effort": ReliabilityPolicy.BEST_EFFORT}
RVIZ_DURABILITY = {"Volatile": DurabilityPolicy.VOLATILE, "Transient Local": DurabilityPolicy.TRANSIENT_LOCAL}
RVIZ_TYPES = {"rviz_default_plugins/Map": "nav_msgs/msg/OccupancyGrid",
              "rviz_default_plugins/Image": "sensor_msgs/msg/Image",
              "rviz_default_plugins/PointCloud2": "sensor_msgs/msg/PointCloud2"}
INPUT_TOPIC = SPECS["input_topic"].default


def _grid() -> GridSpec:
    """The bundled model's grid when it exists (what the node publishes with no checkpoint), else the default grid."""
    from rolls_core import checkpoint

    bundled = ROOT / "rolls_core" / "weights" / "default.pt"
    return checkpoint.load(bundled).grid if bundled.is_file() else GridSpec()


def test_rviz_config_shows_the_node_topics_with_their_qos_in_the_grid_frame():
    config = yaml.safe_load((ROOT / "params" / "rolls.rviz").read_text())
    manager = config["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == _grid().frame_id == GridSpec().frame_id
    shown = {}
    for display in manager["Displays"]:
        if "Topic" not in display:
            assert display["Class"] == "rviz_default_plugins/Grid"
            continue
        topic = display["Topic"]
        name = topic["Value"]
        if name == INPUT_TOPIC:
            qos, msg_type = INPUT_QOS, "sensor_msgs/msg/PointCloud2"
        else:
            assert name in OUTPUT_TYPES, f"{display['Name']}: the node does not publish {name}"
            qos, msg_type = PUBLISHED_QOS[name], OUTPUT_TYPES[name]
        assert RVIZ_TYPES[display["Class"]] == msg_type, display["Name"]
        assert RVIZ_RELIABILITY[topic["Reliability Policy"]] == qos.reliability, display["Name"]
        assert RVIZ_DURABILITY[topic["Durability Policy"]] == qos.durability, display["Name"]
        assert "Update Topic" not in display  # the node publishes whole grids, no _updates topic
        shown[name] = display
    assert set(shown) == {OCCUPANCY_TOPIC, "/rolls/height", OCCUPANCY_3D_TOPIC, "/rolls/bev_segmentation/color",
                          DYNAMIC_TOPIC, DYNAMIC_GRID_TOPIC, INPUT_TOPIC}
    assert shown[OCCUPANCY_3D_TOPIC]["Size (m)"] == pytest.approx(_grid().voxel_size[0])
    # the shipped QoS, spelled out: the grid is latched for late joiners, the radar input best effort
    assert shown[OCCUPANCY_TOPIC]["Topic"]["Durability Policy"] == "Transient Local"
    assert shown[INPUT_TOPIC]["Topic"]["Reliability Policy"] == "Best Effort"


def test_nav2_costmap_takes_the_grid_and_the_voxels_as_the_node_publishes_them():
    params = yaml.safe_load((ROOT / "params" / "nav2_costmap_rolls.yaml").read_text())
    costmap = params["local_costmap"]["local_costmap"]["ros__parameters"]
    grid = _grid()
    assert costmap["robot_base_frame"] == grid.frame_id
    assert costmap["rolling_window"] is True and costmap["resolution"] == pytest.approx(grid.voxel_size[0])
    # the window holds the whole grid in any heading (its far corner from the robot)
    reach = max(abs(v) for v in (*grid.x_range, *grid.y_range))
    assert min(costmap["width"], costmap["height"]) >= 2 * reach
    assert costmap["track_unknown_space"] is True  # -1 cells stay unknown, never free
    assert costmap["lethal_cost_threshold"] == round(100 * SPECS["occupancy_3d.threshold"].default) == 65

    layers = {name: costmap[name] for name in costmap["plugins"]}
    static = [v for v in layers.values() if v["plugin"] == "nav2_costmap_2d::StaticLayer"]
    obstacle = [v for v in layers.values() if v["plugin"] in ("nav2_costmap_2d::ObstacleLayer",
                                                               "nav2_costmap_2d::VoxelLayer")]
    assert len(static) == 1 and len(obstacle) == 1
    (static,), (obstacle,) = static, obstacle
    assert static["map_topic"] == OCCUPANCY_TOPIC and OUTPUT_TYPES[OCCUPANCY_TOPIC] == "nav_msgs/msg/OccupancyGrid"
    # StaticLayer subscribes reliable, transient local exactly when map_subscribe_transient_local
    assert static["map_subscribe_transient_local"] == (
        PUBLISHED_QOS[OCCUPANCY_TOPIC].durability == DurabilityPolicy.TRANSIENT_LOCAL)
    assert PUBLISHED_QOS[OCCUPANCY_TOPIC].reliability == ReliabilityPolicy.RELIABLE
    assert static["subscribe_to_updates"] is False and OCCUPANCY_TOPIC + "_updates" not in OUTPUT_TYPES

    band = ObstacleConfig().band
    sources = obstacle["observation_sources"].split()
    assert sources
    for name in sources:
        src = obstacle[name]
        assert src["topic"] in OUTPUT_TYPES, f"{name}: the node does not publish {src['topic']}"
        assert "sensor_msgs/msg/" + src["data_type"] == OUTPUT_TYPES[src["topic"]]
        assert src["marking"] is True and src["clearing"] is False
        assert src["sensor_frame"] in ("", grid.frame_id)
        assert (src["min_obstacle_height"], src["max_obstacle_height"]) == pytest.approx(band) == (0.25, 2.0)
        assert obstacle["max_obstacle_height"] >= src["max_obstacle_height"]
        corner = max(abs(x) for x in grid.x_range) ** 2 + max(abs(y) for y in grid.y_range) ** 2
        assert src["obstacle_max_range"] >= corner ** 0.5
    assert {OCCUPANCY_3D_TOPIC, DYNAMIC_TOPIC} <= {obstacle[n]["topic"] for n in sources}
