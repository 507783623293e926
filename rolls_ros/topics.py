"""The node's output topics and their message types (DESIGN.md section 7): the one list the
pipeline, the node's publishers and ``rolls replay`` (bag writing, live recording) all read."""
from __future__ import annotations

from rolls_core.temporal import DYNAMIC_GRID_TOPIC, DYNAMIC_TOPIC  # the moving detections

OCCUPANCY_TOPIC = "/rolls/occupancy"
HEIGHT_TOPIC = "/rolls/height"
OCCUPANCY_3D_TOPIC = "/rolls/occupancy_3d"
BEV_SEG_TOPIC = "/rolls/bev_segmentation"
BEV_SEG_COLOR_TOPIC = BEV_SEG_TOPIC + "/color"
DIAGNOSTICS_TOPIC = "/diagnostics"

# Output topic -> message type, in the order they are written.
OUTPUT_TYPES = {
    OCCUPANCY_TOPIC: "nav_msgs/msg/OccupancyGrid",
    HEIGHT_TOPIC: "sensor_msgs/msg/Image",
    OCCUPANCY_3D_TOPIC: "sensor_msgs/msg/PointCloud2",
    BEV_SEG_TOPIC: "sensor_msgs/msg/Image",
    BEV_SEG_COLOR_TOPIC: "sensor_msgs/msg/Image",
    DYNAMIC_TOPIC: "sensor_msgs/msg/PointCloud2",
    DYNAMIC_GRID_TOPIC: "nav_msgs/msg/OccupancyGrid",
    DIAGNOSTICS_TOPIC: "diagnostic_msgs/msg/DiagnosticArray",
}
